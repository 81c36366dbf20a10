import gymnasium as gym
import numpy as np
import pytest

import sb3_pgra  # noqa: F401  (registers the ids)
from sb3_pgra.envs.catalogue import catalogue_click_model, make_catalogue_recommender, synthetic_item_features
from sb3_pgra.envs.click_logs import synthetic_item_structure

SMALL = {"n_items": 4000, "clicks_per_item": 20}


def test_item_features_place_an_items_group_and_depth():
    features = synthetic_item_features(4000, dim=8, noise=0.0, seed=3)
    structure = synthetic_item_structure(4000, seed=3)
    assert features.shape == (4000, 8) and features.index.equals(structure.index)
    values, group = features.to_numpy(), structure["group"].to_numpy()
    assert values.dtype == np.float32 and np.abs(values).max() <= 1.0
    # Without noise, a group's items share its direction; the depth runs from -1 to 1 along the progression.
    first = values[group == 0]
    np.testing.assert_allclose(first[:, :-1], first[:1, :-1].repeat(len(first), 0), rtol=1e-6)
    depth = structure["depth"].to_numpy()[group == 0]
    assert first[np.argmin(depth), -1] == -1.0 and first[np.argmax(depth), -1] == values[:, -1].max()
    # Related groups (neighbours on the ring) point alike, groups across it do not: 3 of 4 terms shared, or none.
    _, first_items = np.unique(group, return_index=True)
    directions = values[first_items, :-1] / np.linalg.norm(values[first_items, :-1], axis=1, keepdims=True)
    neighbours = (directions * np.roll(directions, -1, axis=0)).sum(axis=1)
    across = (directions * np.roll(directions, -len(directions) // 2, axis=0)).sum(axis=1)
    assert neighbours.mean() > 0.6 and abs(across.mean()) < 0.15
    np.testing.assert_array_equal(values, synthetic_item_features(4000, dim=8, noise=0.0, seed=3).to_numpy())


def test_noise_moves_the_features_and_bad_widths_are_refused():
    plain, noisy = (synthetic_item_features(500, dim=4, noise=noise).to_numpy() for noise in (0.0, 0.2))
    assert 0.01 < np.abs(plain - noisy).mean() < 0.5
    with pytest.raises(ValueError, match="at least 2"):
        synthetic_item_features(500, dim=1)


def test_catalogue_keeps_every_clicked_item_and_rewards_the_deepest():
    model = catalogue_click_model(**SMALL)
    structure = synthetic_item_structure(SMALL["n_items"])
    assert len(model.item_ids) > 0.99 * SMALL["n_items"]  # no 100-click filter: nearly all items clicked
    assert model.item_clicks.min() >= 1 and len(model.clicks) == pytest.approx(20 * SMALL["n_items"], rel=0.05)
    rewarded = model.rewards > 0
    assert rewarded.mean() == pytest.approx(0.05, abs=0.005) and model.rewards.max() == 100.0
    depth = structure.loc[model.item_ids, "depth"].to_numpy()
    assert depth[rewarded].min() >= depth[~rewarded].max() - 1  # the deepest items, by the Tutorials rule
    np.testing.assert_array_equal(model.features, synthetic_item_features(SMALL["n_items"]).loc[model.item_ids].to_numpy())


def test_registered_catalogue_steps_and_its_kwargs_size_it():
    env = gym.make("sb3_pgra/Catalogue-v0", **SMALL).unwrapped
    assert env.action_space.n == len(catalogue_click_model(**SMALL).item_ids)
    assert env.observation_space.shape == (32,) and env.action_features.shape == (env.action_space.n, 16)
    obs, _ = env.reset(seed=0)
    rewards = []
    for action in np.random.default_rng(0).integers(env.action_space.n, size=500).tolist():
        obs, reward, terminated, truncated, _ = env.step(action)
        assert env.observation_space.contains(obs)
        rewards.append(reward)
        if terminated or truncated:
            env.reset()
    assert 0 < np.count_nonzero(rewards) < 500
    assert make_catalogue_recommender(**SMALL, max_steps=7).model is env.model  # one model per argument set
