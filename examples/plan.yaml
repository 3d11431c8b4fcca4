# examples/plan.py: plan with a pretrained world model in its game (the paper's Monte Carlo planning, §6.2.2).
world: maze                      # maze (swb/Maze-v0) | foodchase (swb/FoodChase3D-v0)
model:
  kind: swb                      # swb | aesmc (the unstructured baseline)
  checkpoint: null               # a world model file; null = the shipped model of the world and kind
  reward_head: null              # a reward head file (torchrl_swb.reward); null = the shipped one
planner:
  kind: rs                       # rs (random shooting) | mcts (MCTS-lite: UCT over the first actions)
  simulator: belief              # belief (futures imagined by the world model) | true (copies of the env: the ceiling)
  num_particles: 10              # K of the belief the futures start from
  num_futures: 40                # simulated futures per decision (the same for every K)
  depth: 6                       # steps per future
  gamma: 0.9
  tree_depth: 2                  # mcts only: action levels in the tree
  wave: 10                       # mcts only: simulations run together
env:
  episodes: 2
  max_steps: 50
  seed: 25000                    # reset seed of the first episode (benchmarks/planning.py's table uses 20000+)
gif: true                        # OUT/episodeE.gif: the observations with the imagined futures over them
out: outputs/plan
seed: 0
threads: 2

hydra:
  run:
    dir: outputs/hydra/plan/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
  help:                          # `swb-plan --help` and `python examples/plan.py --help`: plain text
    template: |-
      swb-plan: plan with a pretrained world model in its game (random shooting or MCTS-lite on the belief).

      Each step the env's frame updates the belief (SWBTransform, K particles); the planner imagines
      futures from particles drawn by weight with the world model's prior and scores them with the
      reward head; the best first action is taken. Prints each episode's return; writes
      OUT/summary.json and, with gif=true, OUT/episodeE.gif (every file of every imagined future
      drawn over the observation, bright for the futures of the chosen action).

      Options (KEY=VALUE, hydra overrides; the defaults are examples/plan.yaml's, [now] as set):
        world=NAME                maze | foodchase [${world}]
        model.kind=KIND           swb | aesmc [${model.kind}]
        model.checkpoint=FILE     a world model file (null: the shipped one) [${model.checkpoint}]
        model.reward_head=FILE    a reward head file (null: the shipped one) [${model.reward_head}]
        planner.kind=KIND         rs | mcts [${planner.kind}]
        planner.simulator=KIND    belief | true [${planner.simulator}]
        planner.num_particles=K   particles of the belief [${planner.num_particles}]
        planner.num_futures=F     futures per decision [${planner.num_futures}]
        planner.depth=D           steps per future [${planner.depth}]
        env.episodes=E            episodes [${env.episodes}]
        env.max_steps=T           steps per episode [${env.max_steps}]
        gif=BOOL                  write the GIFs [${gif}]
        out=DIR                   where it writes [${out}]
        threads=N                 torch threads [${threads}]

      Examples:
        swb-plan
        swb-plan world=foodchase planner.kind=mcts planner.num_particles=30
        python examples/plan.py env.episodes=1 env.max_steps=10          (the same job, from a checkout)
