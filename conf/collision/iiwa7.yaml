# Collision bodies of the KUKA LBR iiwa 7 R800 (ikml.collision.build_collision_model), in the frames
# of its DH chain (ikml.robot.from_dh: base, link1..link7, flange). Frame link<i> has its origin on
# joint i's axis with z along it, and link i runs from there along +z by d_i to joint i+1 (every
# a_i is 0), so these bodies hold for both sets of twists (iiwa7, iiwa7_std): the frames differ
# only by rotations about their own z, and every body is round about z. Millimetres.
# A capsule (segment a-b, radius r) becomes spheres along the segment that cover it exactly and
# overshoot it by at most tol_m (ikml.collision.spheres.capsule_spheres); a sphere stays itself.
# Sizes: approximate, from KUKA's published dimensions (round housings ~130-170 mm across, the base
# ~200 mm), not fitted to a mesh; the joint housings are spheres at the joint centres (shoulder,
# elbow, wrist) and the links capsules between them, so every point of the segment between two
# consecutive joint origins lies at least 35 mm deep inside the union (the joint centres 70-85 mm;
# from the wrist to the flange: 14 mm at the flange, where the capsule of link 7 ends 14 mm past it).
# The table the sizes are for (checked against the robot's): another table needs its own file.
dh: {d_mm: [340, 0, 400, 0, 400, 0, 126], a_mm: [0, 0, 0, 0, 0, 0, 0]}
bodies:
  base:  # mounting base and joint 1's housing, 0-150 mm: stands on the table
    world_exempt: true
    capsules: [{a_mm: [0, 0, 50], b_mm: [0, 0, 110], r_mm: 100}]
  link1:  # joint 1's output, up to joint 2's housing
    capsules: [{a_mm: [0, 0, 160], b_mm: [0, 0, 270], r_mm: 75}]
  link2:  # joint 2's housing: the shoulder (joints 2 and 3 meet at its centre)
    spheres: [{c_mm: [0, 0, 0], r_mm: 85}]
  link3:  # upper arm, shoulder to elbow (400 mm)
    capsules: [{a_mm: [0, 0, 70], b_mm: [0, 0, 330], r_mm: 70}]
  link4:  # joint 4's housing: the elbow
    spheres: [{c_mm: [0, 0, 0], r_mm: 80}]
  link5:  # forearm, elbow to wrist (400 mm)
    capsules: [{a_mm: [0, 0, 70], b_mm: [0, 0, 330], r_mm: 65}]
  link6:  # joint 6's housing: the wrist (joints 6 and 7 meet at its centre)
    spheres: [{c_mm: [0, 0, 0], r_mm: 70}]
  link7:  # joint 7's output to the flange (126 mm); a tool is not part of the arm
    capsules: [{a_mm: [0, 0, 20], b_mm: [0, 0, 90], r_mm: 50}]
