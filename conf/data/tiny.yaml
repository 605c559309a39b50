# A few thousand rows (3^7 = 2,187) for tests and smoke runs: seconds to generate.
name: tiny
grid_per_joint: 3
noise_rad: 0.1
test_fraction: 0.25
seed: 0
max_rows: null
