# The token policy's labelled rollouts on MetaWorld MT10 (the LIBERO-10 stand-in), built once
# by envs.datasets.rollout_dataset (what `python trainers/collect_rollouts.py` writes) and
# cached under $TORCHRL_TDQC_HOME.
kind: metaworld
suite: mt10
tasks: null          # null: all ten; or a list, e.g. [reach-v3, door-open-v3]
num_episodes: 50     # per task, over distinct seeded task variations
seed: 0
max_steps: 500
num_workers: 2
policy: {}           # envs.bc.BCConfig overrides (num_demos, hidden_sizes, steps, seed)
diversity: null      # or {share, temperature, step_prob, seed} (envs.diversity.ActionDiversity): non-greedy episodes
