# Solve the chunks on Ray actors (pip install 'ikml[cluster]'). No address: a local Ray with
# num_workers CPUs is started and stopped by the stage. A cluster: `ray start --head` there,
# then engine.address=auto on a node of it, or engine.address=ray://<head>:10001 from outside.
_target_: ikml.batch.engines.RayEngine
address: null
num_workers: 2
cpus_per_worker: 1
gpus_per_worker: 0
threads_per_worker: 1    # torch threads per actor: the actors are the parallelism
runtime_env: null        # e.g. {pip: [ikml]} when the cluster's nodes lack the package
