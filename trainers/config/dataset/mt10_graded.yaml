# MT10 with graded, within-task-uncertain outcomes, reached by knobs a real deployment has
# (chosen on the policy's own success rates over other variations; the docs' Results page has them): tasks the policy masters get fewer demonstrations (1-2), the hard ones
# more (20), and the deployed robot's sensors carry Gaussian noise (std 0.01 on every observation
# entry, seeded per episode). The labels are the physics' own; the probabilities the policy's own.
kind: metaworld
suite: mt10
tasks: null
num_episodes: 50
seed: 0
max_steps: 500
num_workers: 2
policy:
  task_num_demos:
    reach-v3: 20
    push-v3: 20
    pick-place-v3: 20
    peg-insert-side-v3: 20
    door-open-v3: 1
    drawer-close-v3: 1
    button-press-topdown-v3: 1
    window-close-v3: 1
    drawer-open-v3: 2
    window-open-v3: 2
deployment:
  obs_noise: 0.01
