# Defaults of the learning benchmark, per env family and algorithm. Each choice names its source.
# Keys under `hyperparams` go to the SB3 algorithm, `policy_kwargs` to its policy, `pgra` to
# ActionRepresentationCallback, `wrapper` to VecActionEmbedding. Override any of them from the command line
# with --set. The table's softmax temperature is the library's default, learned (RESULTS.md 11-12, the Maze sections);
# --set wrapper.temperature=1.0 gives the paper's fixed one (the results before 2026-12-14 used it).
# A string for wrapper.action_features names an attribute of the env that holds them, e.g.
# --set wrapper.action_features=actuator_bits (the Maze's actuator bits: rows = h(bits)).

maze:                      # maze4, maze8, maze12, maze16, maze20, maze24 (sb3_pgra/Maze{n}-v0)
  n_envs: 8                # ours: 2 cores, cheap env
  features: fourier        # paper, Appendix D: 3rd-order coupled Fourier basis of the position
  embedding_dim: 2         # paper, Appendix D: d = 2 on the Maze
  algorithms:
    a2c:
      hyperparams: {}      # SB3 defaults (n_steps 5, RMSprop 7e-4, gamma 0.99)
    ppo:
      hyperparams:         # SB3 defaults but for the rollout size, as for ppo-pgra
        n_steps: 256       # measured: with SB3's 2048 (16k steps per update), PPO + PG-RA made too
        batch_size: 256    # few updates to ever reach the goal on 2^12 (RESULTS.md, "Maze: what the shipped defaults rest on"); 8x more here
    a2c-pgra:
      hyperparams: {}      # SB3 defaults, as the vanilla baseline
      policy_kwargs:
        log_std_init: 0.239   # std 1.27 (variance 1.6, the paper's range): samples reach the table's edge
        # squash_mean stays off: measured, it makes A2C's std collapse and the policy fail late (RESULTS.md, "Maze: what the shipped defaults rest on")
      pgra:
        freeze: true          # paper, Appendix D: on the Maze the representation is trained once
    ppo-pgra:
      hyperparams: {n_steps: 256, batch_size: 256}   # as the vanilla baseline above
      policy_kwargs:
        log_std_init: 0.239
      pgra:
        freeze: true
    trpo:                  # sb3-contrib's TRPO: its defaults but for the rollout size, as PPO's
      hyperparams: {n_steps: 256, batch_size: 256}
    trpo-pgra:
      hyperparams: {n_steps: 256, batch_size: 256}
      policy_kwargs:
        log_std_init: 0.239
      pgra:
        freeze: true
    ddpg: &ddpg            # prior work (Dulac-Arnold et al. 2015): DDPG through a fixed random table
      hyperparams:
        tau: 0.001         # paper, Appendix D: DPG's target update rate "fixed to its default 0.001"
        learning_starts: 50000   # ours: a uniform warm-up over the box; measured on maze8: with 10k the
                                 # buffer held no goal transition and DDPG never found the goal
        batch_size: 256    # SB3 default; one gradient step per 8-env step (SB3's train_freq 1)
      policy_kwargs:
        net_arch: [64, 64] # paper, Appendix D: hidden layers searched in {64, 128, 256}
      action_noise_std: 0.5  # ours: Gaussian noise on the actor's [-1, 1] output (SB3 DDPG has none by default);
                             # measured (diagnostics box): noise walks through the true displacements
                             # visited 53-73 of 100 maze cells with std 0.2, 98-100 with 0.5
      wrapper:
        action_bound: 1.0  # the actor's tanh box is the table's [-1, 1]^d
    ddpg-prior: *ddpg      # prior work with a-priori features: the Maze's true displacements
    ddpg-pgra:
      <<: *ddpg
      pgra:
        freeze: true       # as a2c-pgra
    td3-pgra:              # DPG-RA with TD3: the DDPG settings above, so that only the learner differs;
      <<: *ddpg            # TD3's own (twin critics, policy_delay 2, target noise 0.2) are SB3's defaults
      pgra:
        freeze: true

recommender:               # tutorials, software and their -choice[-sigma<σ>] twins (sb3_pgra/Tutorials-v0, ...)
  n_envs: 8
  # ours, every learner alike: rewards scaled by VecNormalize (observations not). Rewards of up to 100
  # make returns of ~1000 at γ 0.9, and A2C clips the whole gradient to norm 0.5, value head included;
  # measured on tutorials-choice, seed 0, A2C + PG-RA: eval return 102 at 200k steps without, 446 at 118k with
  normalize_reward: true
  features: none           # the state is already item features (SVD of the transition matrix)
  embedding_dim: 16        # paper, Appendix D: {16, 32, 64} on the real domains
  algorithms:
    a2c:
      hyperparams: &recommender {gamma: 0.9}   # paper, Appendix D: gamma 0.9
    ppo:
      hyperparams: *recommender
    a2c-pgra:
      hyperparams: *recommender
      # std 0.5 (variance 0.25, of the paper's Appendix D grid {0.1, 0.25, 1, learned}); measured
      # (RESULTS.md, "Recommenders with a choice-model user"): with std 1 the followed share stayed at the
      # random 2% for 200k steps; 0.5 maps 79% of samples around a row of the learned table to that row
      policy_kwargs: &recommender_policy {squash_mean: true, log_std_init: -0.693}
      pgra: &recommender_pgra
        freeze: false         # paper, Appendix D: the representation keeps learning on these domains
        # ours: the initial phase fits on 100k of the click log's transitions, not on random
        # recommendations (measured, diagnostics recommender-table: random ones are followed 2.4% of
        # the time and leave the table at chance; the log's give 99% held-out accuracy). Online
        # updates use only followed recommendations (transition_filter "auto" -> the env's
        # "accepted"; measured: on all transitions the held-out accuracy fell from 0.99 to 0.21)
        logged_transitions: 100000
    ppo-pgra:
      hyperparams: *recommender
      policy_kwargs: *recommender_policy
      pgra: *recommender_pgra
    trpo:
      hyperparams: *recommender
    trpo-pgra:
      hyperparams: *recommender
      policy_kwargs: *recommender_policy
      pgra: *recommender_pgra
    ddpg: &ddpg_recommender
      <<: *ddpg
      # the paper's gamma; tau and batch as on the Maze; a shorter warm-up (no sparse goal to find)
      hyperparams: {gamma: 0.9, tau: 0.001, learning_starts: 10000, batch_size: 256}
    ddpg-prior: *ddpg_recommender   # the a-priori item features the state is made of
    ddpg-pgra:
      <<: *ddpg_recommender
      pgra: *recommender_pgra
    td3-pgra:
      <<: *ddpg_recommender
      pgra: *recommender_pgra

moves:                     # moves<n>: a user's own env, n random 2-D moves (benchmarks/domains.py)
  n_envs: 8
  features: none
  embedding_dim: 2         # VecActionEmbedding's default, and the moves' own dimension
  algorithms:              # what a newcomer writes: SB3's and the callback's defaults
    a2c: {hyperparams: {}}
    a2c-pgra: {hyperparams: {}}

default:                   # any other gymnasium id with a Discrete action space
  n_envs: 8
  features: none
  embedding_dim: 16        # paper, Appendix D: {16, 32, 64} on the real domains
  algorithms:
    a2c: {hyperparams: {}}
    ppo: {hyperparams: {}}
    a2c-pgra:
      hyperparams: {}
      policy_kwargs: {squash_mean: true}
      pgra: {freeze: false}   # paper, Appendix D: keeps learning on the real domains
    ppo-pgra:
      hyperparams: {}
      policy_kwargs: {squash_mean: true}
      pgra: {freeze: false}
    trpo: {hyperparams: {}}
    trpo-pgra:
      hyperparams: {}
      policy_kwargs: {squash_mean: true}
      pgra: {freeze: false}
    ddpg: *ddpg
    ddpg-prior: *ddpg      # needs the env's action_features
    ddpg-pgra:
      <<: *ddpg
      pgra: {freeze: false}
    td3-pgra:
      <<: *ddpg
      pgra: {freeze: false}
