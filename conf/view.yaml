# `python -m ikml.view hybrid=<name>` or `solver=<name>`: live IK in the browser (viser).
# Open http://127.0.0.1:8080 and drag the gizmo. pip install 'ikml[view]'.
defaults:
  - _self_
  - robot: iiwa7
  - paths: default
  - hydra: default
  - data: small          # whose reachable set the "dataset" toggle shows (if generated)
  - optional hybrid: null
  - optional solver: null

task_name: view
hydra:
  job:
    name: view         # the run's log file (view.log), whichever module holds the entry point
hybrid: null
solver: null
view:
  host: 127.0.0.1        # loopback only; 0.0.0.0 serves your network (no authentication!)
  port: 8080             # 0: any free port (printed)
  full_pose: false       # true: the gizmo rotates too and the solver gets (1, 4, 4) poses
  warm_start: true       # seed each solve with the previous solution (smooth dragging)
  tol_mm: 1.0
  rot_tol_deg: 0.5729577951308232  # 0.01 rad (ikml.problem.DEFAULT_ROT_TOL_DEG): full-pose targets
  target: null           # initial target [x, y, z] [m]; null: the flange at a bent home pose
  seed: 0                # solver generator: the same target always gets the same answer
  n_workspace_points: 10000   # FK of uniform joint vectors: the workspace cloud
  n_dataset_points: 10000     # a random subset of the dataset's positions
  show_workspace: false
  show_dataset: false
  # collision-aware solving (ikml.solve's world / self_collision / collision_margin_m): the
  # viewer draws the obstacles and its solves and paths keep clear of them
  world: null            # a scene of conf/world (table_shelf, bins, cage), a YAML path; null: none
  self_collision: false  # also keep the arm's links apart
  collision_margin_m: 0.0  # collision-free: every distance >= this [m]
  screenshot: null       # PATH: save a headless-Chromium PNG of the page and exit
  screenshot_size: [1200, 800]
  screenshot_settle_s: 5.0
