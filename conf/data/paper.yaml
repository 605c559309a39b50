# The paper's dataset (sec. II.E): 8 values per joint over its limits (8^7 = 2,097,152 rows),
# uniform noise in ±0.1 rad on every angle (clipped to the limits), 25 % test split.
name: paper
grid_per_joint: 8
noise_rad: 0.1
test_fraction: 0.25
seed: 0
max_rows: null
