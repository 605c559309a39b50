# A table and a cage of four posts and a top frame around the arm's front workspace. Metres, base
# frame; posts and bars are capsules.
name: cage
boxes:
  - {center: [0.45, 0.0, -0.035], size: [1.3, 1.4, 0.05]}          # table
capsules:
  - {a: [0.25, 0.55, 0.0], b: [0.25, 0.55, 0.9], radius: 0.02}
  - {a: [0.25, -0.55, 0.0], b: [0.25, -0.55, 0.9], radius: 0.02}
  - {a: [0.85, 0.55, 0.0], b: [0.85, 0.55, 0.9], radius: 0.02}
  - {a: [0.85, -0.55, 0.0], b: [0.85, -0.55, 0.9], radius: 0.02}
  - {a: [0.25, 0.55, 0.9], b: [0.85, 0.55, 0.9], radius: 0.02}
  - {a: [0.25, -0.55, 0.9], b: [0.85, -0.55, 0.9], radius: 0.02}
  - {a: [0.85, 0.55, 0.9], b: [0.85, -0.55, 0.9], radius: 0.02}
spheres:
  - {center: [0.55, 0.0, 0.95], radius: 0.08}                      # a lamp over the middle
