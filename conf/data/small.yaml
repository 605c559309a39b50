# The paper's grid at 5 values per joint (5^7 = 78,125 rows): the quick-start default, a second to build.
name: small
grid_per_joint: 5
noise_rad: 0.1
test_fraction: 0.25
seed: 0
max_rows: null
