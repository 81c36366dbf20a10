"""
Writes the saved artefacts ``tests/test_saved_artefacts.py`` loads: a model and a wrapper as a
release saved them, with the actions they mapped to. Run from a checkout of the release being
frozen (these were written at 5d87b5f, before the table's ownership became explicit):

    PYTHONPATH=<checkout> python tests/data/make_saved_artefacts.py tests/data
"""

import sys
from pathlib import Path

import numpy as np
from stable_baselines3 import A2C
from stable_baselines3.common.env_util import make_vec_env

from sb3_pgra import ActionRepresentationCallback, PGRAPolicy, VecActionEmbedding

out = Path(sys.argv[1])
env = VecActionEmbedding(make_vec_env("sb3_pgra/Maze4-v0", n_envs=2, seed=0), embedding_dim=2)
model = A2C(PGRAPolicy, env, n_steps=8, seed=0)
model.learn(160, callback=ActionRepresentationCallback(initial_phase_steps=400, seed=0))
model.save(out / "a2c_pgra_maze4.zip")
env.save(str(out / "vec_action_embedding_maze4.pkl"))
observations = np.random.default_rng(0).uniform(0, 1, (8, 2)).astype(np.float32)
embeddings = np.random.default_rng(1).uniform(-1.5, 1.5, (8, 2)).astype(np.float32)
np.savez(
    out / "saved_mappings.npz",
    observations=observations,
    embeddings=embeddings,
    predicted=model.policy.predict_discrete(observations),
    mapped=env.embeddings_to_actions(embeddings),
)
