# The (seed, method) jobs on this machine: num_workers spawned processes (one thread each) side
# by side, or 1 to run them one after the other in this process (with per-epoch bars).
name: local
num_workers: 2
