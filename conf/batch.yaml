# `python -m ikml.batch batch.input=targets.npy batch.output=DIR solver=lm` (or hybrid=<name>):
# solve a file of targets, or a sampler's, in resumable chunks; engine=ray spreads the chunks.
defaults:
  - _self_
  - robot: iiwa7
  - paths: default
  - hydra: default
  - engine: local
  - optional hybrid: null
  - optional solver: null

task_name: batch
hydra:
  job:
    name: batch        # the run's log file (batch.log), whichever module holds the entry point
hybrid: null
solver: null
torch_threads: null    # intra-op threads of this process (local engine); e.g. 1 on a busy CPU
batch:
  input: null          # .npy (N, 3) [m] or (N, 4, 4); .csv / .parquet with columns x, y, z [m]
  sampler: null        # instead of input: 'batch.sampler={_target_:ikml.targets.ReachableSampler}'
  n_targets: null      # rows to draw from the sampler
  output: null         # DIR: q.npy, err_mm.npy, success.npy, iterations.npy, summary.json
  chunk_size: 65536    # rows per chunk: bounds memory, and the work lost to a kill
  seed: 0              # chunk i's solver generator (and sampler) is seeded from (seed, i)
  tol_mm: 1.0
  rot_tol_deg: 0.5729577951308232  # 0.01 rad (ikml.problem.DEFAULT_ROT_TOL_DEG); pose targets only
  device: auto         # cuda when available, else cpu
  overwrite: false     # true: discard a previous run in DIR instead of resuming it
  keep_chunks: false   # true: keep DIR/chunks/*.npz after assembling
  progress: true
