# torchrl_tdqc.data.synthetic.HiddenProgressTask: a partially observed process with exact values
# (no simulator, seconds to build); handy for tests and for trying the pipeline.
kind: synthetic
num_tasks: 10
num_episodes: 500
seed: 0
obs_dim: 4
noise: 1.0
action_dims: 4
vocab: 16
top_k: 10
