# A table the arm stands on (top 1 cm below its base), a two-board shelf in front, a wall behind
# and two boxes on the table. Metres and radians in the robot's base frame (x forward, z up);
# sized for a ~0.85 m reach arm (Panda, iiwa7_std, xArm7).
name: table_shelf
boxes:
  - {center: [0.45, 0.0, -0.035], size: [1.3, 1.4, 0.05]}          # table
  - {center: [0.78, 0.0, 0.30], size: [0.30, 0.80, 0.02]}          # shelf, lower board
  - {center: [0.78, 0.0, 0.62], size: [0.30, 0.80, 0.02]}          # shelf, upper board
  - {center: [0.94, 0.0, 0.45], size: [0.02, 0.80, 0.95]}          # shelf, back
  - {center: [0.78, 0.41, 0.45], size: [0.30, 0.02, 0.95]}         # shelf, left side
  - {center: [0.78, -0.41, 0.45], size: [0.30, 0.02, 0.95]}        # shelf, right side
  - {center: [-0.45, 0.0, 0.5], size: [0.02, 1.4, 1.1]}            # wall behind
  - {center: [0.40, -0.42, 0.05], size: [0.10, 0.10, 0.10], rpy: [0.0, 0.0, 0.4]}
  - {center: [0.30, 0.45, 0.08], size: [0.08, 0.12, 0.16], rpy: [0.0, 0.0, -0.3]}
