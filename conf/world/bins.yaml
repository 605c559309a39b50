# Two open bins on a table, left and right of the arm. Metres, base frame.
name: bins
boxes:
  - {center: [0.45, 0.0, -0.035], size: [1.3, 1.4, 0.05]}          # table
  # left bin: floor and four walls, 0.30 x 0.40 x 0.15 m
  - {center: [0.45, 0.40, 0.005], size: [0.30, 0.40, 0.01]}
  - {center: [0.30, 0.40, 0.075], size: [0.01, 0.40, 0.15]}
  - {center: [0.60, 0.40, 0.075], size: [0.01, 0.40, 0.15]}
  - {center: [0.45, 0.20, 0.075], size: [0.30, 0.01, 0.15]}
  - {center: [0.45, 0.60, 0.075], size: [0.30, 0.01, 0.15]}
  # right bin
  - {center: [0.45, -0.40, 0.005], size: [0.30, 0.40, 0.01]}
  - {center: [0.30, -0.40, 0.075], size: [0.01, 0.40, 0.15]}
  - {center: [0.60, -0.40, 0.075], size: [0.01, 0.40, 0.15]}
  - {center: [0.45, -0.20, 0.075], size: [0.30, 0.01, 0.15]}
  - {center: [0.45, -0.60, 0.075], size: [0.30, 0.01, 0.15]}
