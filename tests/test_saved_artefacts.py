"""Models and wrappers saved by an earlier release load, and map as they did (tests/data/make_saved_artefacts.py)."""

import warnings
from pathlib import Path

import numpy as np
import torch as th
from conftest import maze_venv
from stable_baselines3 import A2C

from sb3_pgra import UnfittedTableWarning, VecActionEmbedding

DATA = Path(__file__).parent / "data"


def test_a_saved_model_and_wrapper_load_and_map_as_they_did():
    saved = np.load(DATA / "saved_mappings.npz")
    model = A2C.load(DATA / "a2c_pgra_maze4.zip")
    np.testing.assert_array_equal(model.policy.predict_discrete(saved["observations"]), saved["predicted"])
    assert model.action_space.representation is None  # the saved space names no table; the policy holds its own
    th.manual_seed(0)
    wrapper = VecActionEmbedding.load(str(DATA / "vec_action_embedding_maze4.pkl"), maze_venv(4))
    drawn = th.rand(3)
    th.manual_seed(0)
    th.testing.assert_close(drawn, th.rand(3))  # loading draws nothing: a seeded run after it goes on as before
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnfittedTableWarning)  # its table was fitted before it was saved
        np.testing.assert_array_equal(wrapper.embeddings_to_actions(saved["embeddings"]), saved["mapped"])
        wrapper.reset()
        infos = wrapper.step(saved["embeddings"][:2])[3]
    assert [info["discrete_action"] for info in infos] == saved["mapped"][:2].tolist()
    assert not hasattr(wrapper.action_representation, "_owner_ref")
    # ĝ was saved as a plain Sequential beside the table's standardisation buffers: both ways in keep it whole.
    obs = th.as_tensor(saved["observations"])
    from_zip = model.policy.action_representation.transition_encoder
    from_pickle = wrapper.action_representation.transition_encoder
    assert not th.all(from_zip.input_std == 1)  # the fitted standardisation, not a fresh one
    th.testing.assert_close(from_zip.encode(obs, obs.flip(0)), from_pickle.encode(obs, obs.flip(0)))


def test_a_saved_model_given_a_fresh_env_maps_its_predictions_through_its_table():
    env = VecActionEmbedding(maze_venv(4), embedding_dim=2)
    model = A2C.load(DATA / "a2c_pgra_maze4.zip", env=env)
    embeddings, _ = model.predict(env.reset(), deterministic=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnfittedTableWarning)
        infos = env.step(embeddings)[3]
    expected = model.policy.action_representation.map_to_actions(np.asarray(embeddings)).tolist()
    assert [info["discrete_action"] for info in infos] == expected
