# The paper's protocol (section III.B.3): 100 random targets in the workspace sphere, success < 1 mm.
n_targets: 100
sampler:
  _target_: ikml.targets.SphereSampler
seed: 0              # the targets: the same for every method
solve_seed: 1        # random seeds / populations of the solver (per target: solve_seed + i)
tol_mm: 1.0
batch: false         # false: each target solved and timed alone (the paper); true: one batched solve
warmup: 1            # untimed solves before timing (first-call overheads)
reference_check: true  # count targets a strong LM cannot reach (unreachable for every method)
device: auto         # cuda when available, else cpu
label: null          # the method's name in table5.csv (default: the solver's name), e.g. dtnr-single
