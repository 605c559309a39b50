# Every artefact path in one place. root_dir is where you run from (override: paths.root_dir=/data/ikml).
root_dir: ${oc.env:IKML_ROOT,.}
data_dir: ${paths.root_dir}/datasets
ckpt_dir: ${paths.root_dir}/checkpoints
log_dir: ${paths.root_dir}/outputs
output_dir: ${hydra:runtime.output_dir}
