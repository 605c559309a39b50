# The paper's protocol (section III.B.3): 100 random targets in the workspace sphere, success < 1 mm.
n_targets: 100
# position: the paper's sphere points | pose: full flange poses (B, 4, 4) | axis: position + the
# direction of the flange z axis (B, 6, the grasp case). Poses come from joint vectors uniform in
# the limits (reachable by construction: a random orientation at a sphere point rarely is).
# path: n_targets smooth random paths (eval.path), solved by ikml.solve_path.
targets: position
sampler:
  _target_: ${..sampler_of.${..targets}}
  kind: ${..targets}
sampler_of:          # the sampler class of each target kind
  position: ikml.targets.SphereSampler
  pose: ikml.targets.ReachableSampler
  axis: ikml.targets.ReachableSampler
  path: ikml.targets.ReachableSampler  # never built: paths come from eval.path
seed: 0              # the targets: the same for every method
solve_seed: 1        # random seeds / populations of the solver (per target: solve_seed + i)
tol_mm: 1.0
rot_tol_deg: 0.5729577951308232  # 0.01 rad (ikml.problem.DEFAULT_ROT_TOL_DEG): pose and axis targets need it too
batch: false         # false: each target solved and timed alone (the paper); true: one batched solve
warmup: 1            # untimed solves before timing (first-call overheads)
reference_check: true  # count targets a strong LM cannot reach (unreachable for every method)
device: auto         # cuda when available, else cpu
label: null          # the method's name in table5.csv (default: the solver's name), e.g. dtnr-single
# What ranks several refined hypotheses per target (TRAC-IK's solve types, ikml.solvers.ranked):
# speed (the first solution) | closest (to q_current) | posture (to q_ref) | manipulability.
objective: speed
n_hypotheses: null   # start points per target of an objective (null: 8)
n_solutions: null    # K: up to K distinct solutions per target (Table 5: solutions_found)
min_distance_rad: 0.1  # n_solutions: distinct = farther apart than this in some joint [rad]
noise_rad: 0.3       # closest: q_current = the reference's solution + N(0, noise_rad), clamped [rad]
q_ref: null          # posture: (n,) [rad]; null: the middle of the limits
joint_weights: null  # (n,) weights of the joint distance of closest and posture; null: all 1
path:                # eval.targets=path: q(t) = q_a + (q_b - q_a) smoothstep(t) + a sinusoid
  n_waypoints: 100
  kind: pose         # the waypoints' target kind: position | pose | axis
  max_step_rad: 0.3  # success: every step between waypoints within this [rad], none flagged
  span_rad: 1.0      # q_b - q_a uniform in +-span_rad per joint [rad]
  wiggle_rad: 0.05   # the sinusoid's amplitude [rad]
# Collision-aware success (ikml.solve's world / self_collision / collision_margin_m): world=NAME
# on the command line picks a scene of conf/world/; eval.world takes a name, a YAML path or a
# mapping instead. Table 5 then gains world, self_collision, collision_free, min_distance_mm_p50.
world: null
self_collision: false
collision_margin_m: 0.0
