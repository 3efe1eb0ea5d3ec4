# Every (seed, method) job as a Ray task (and, for collect_rollouts.py or a missing MetaWorld dataset,
# every shard_size episodes of the collection). Needs the optional extra: pip install -e ".[ray]".
name: ray
address: null          # null: start a local Ray instance; "auto" or "ray://host:10001" to join a cluster
num_cpus: null         # CPUs of a local instance (null: all)
num_cpus_per_job: 1
runtime_env: null      # e.g. {pip: [torchrl-tdqc]} on a remote cluster; the job code ships by value
