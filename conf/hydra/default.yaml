# Run folders end with $IKML_RUN_ID (the process id, set by the stages' entry points), so two runs
# started in the same second never share one; without it (compose from Python), microseconds.
run:
  dir: ${paths.log_dir}/${task_name}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}_${oc.env:IKML_RUN_ID,${now:%f}}
sweep:
  dir: ${paths.log_dir}/${task_name}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}_${oc.env:IKML_RUN_ID,${now:%f}}
  subdir: ${hydra.job.num}
job:
  chdir: false
