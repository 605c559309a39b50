# The paper's protocol (section III.B.3): 100 random targets in the workspace sphere, success < 1 mm.
n_targets: 100
# position: the paper's sphere points | pose: full flange poses (B, 4, 4) | axis: position + the
# direction of the flange z axis (B, 6, the grasp case). Poses come from joint vectors uniform in
# the limits (reachable by construction: a random orientation at a sphere point rarely is).
targets: position
sampler:
  _target_: ${..sampler_of.${..targets}}
  kind: ${..targets}
sampler_of:          # the sampler class of each target kind
  position: ikml.targets.SphereSampler
  pose: ikml.targets.ReachableSampler
  axis: ikml.targets.ReachableSampler
seed: 0              # the targets: the same for every method
solve_seed: 1        # random seeds / populations of the solver (per target: solve_seed + i)
tol_mm: 1.0
rot_tol_deg: 0.5729  # pose and axis targets: success also needs the rotation error below 0.01 rad
batch: false         # false: each target solved and timed alone (the paper); true: one batched solve
warmup: 1            # untimed solves before timing (first-call overheads)
reference_check: true  # count targets a strong LM cannot reach (unreachable for every method)
device: auto         # cuda when available, else cpu
label: null          # the method's name in table5.csv (default: the solver's name), e.g. dtnr-single
