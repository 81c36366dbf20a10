"""Built-in environments, registered with gymnasium on import of ``sb3_pgra``."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from sb3_pgra.envs.maze import MazeEnv

if TYPE_CHECKING:
    from sb3_pgra.envs.catalogue import make_catalogue_recommender, synthetic_item_features
    from sb3_pgra.envs.click_logs import make_synthetic_recommender, synthetic_click_log, synthetic_item_structure
    from sb3_pgra.envs.click_model import ClickModel, build_click_model
    from sb3_pgra.envs.ngrams import NGramModel
    from sb3_pgra.envs.planning import PlannedPolicy, PlanningResult, plan_recommender
    from sb3_pgra.envs.recommender import NGramRecommenderEnv
    from sb3_pgra.envs.responses import BoostResponse, ChoiceResponse, ResponseModel
    from sb3_pgra.envs.transfer import NeighbourTransfer, neighbour_transfer

# The recommender side needs pandas and scipy (the recsys extra; about 1 s to import): loaded on
# first use, so that Maze users neither install nor pay for them.
_LAZY = {
    **dict.fromkeys(["make_synthetic_recommender", "synthetic_click_log", "synthetic_item_structure"], "click_logs"),
    **dict.fromkeys(["make_catalogue_recommender", "synthetic_item_features"], "catalogue"),
    **dict.fromkeys(["PlannedPolicy", "PlanningResult", "plan_recommender"], "planning"),
    **dict.fromkeys(["ClickModel", "build_click_model"], "click_model"),
    "NGramModel": "ngrams",
    "NGramRecommenderEnv": "recommender",
    **dict.fromkeys(["BoostResponse", "ChoiceResponse", "ResponseModel"], "responses"),
    **dict.fromkeys(["NeighbourTransfer", "neighbour_transfer"], "transfer"),
}


RECSYS_MODULES = ("pandas", "scipy")


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    try:
        module = importlib.import_module(f"{__name__}.{_LAZY[name]}")
    except ModuleNotFoundError as error:
        if error.name not in RECSYS_MODULES:
            raise
        raise ModuleNotFoundError(
            f"sb3_pgra's recommender domains ({name}) need {error.name}, which the recsys extra installs: "
            'pip install "sb3-pgra[recsys]" (the benchmarks and dev extras include it).',
            name=error.name,
        ) from error
    return getattr(module, name)


MAZE_MAX_EPISODE_STEPS = 150


def register_envs() -> None:
    """
    Register ``sb3_pgra/Maze-v0`` (kwarg ``n_actuators``), ``sb3_pgra/Maze{4,8,12,16,20,24}-v0``, the
    synthetic recommender domains ``sb3_pgra/Tutorials-v0`` (1498 items) and
    ``sb3_pgra/SoftwareTools-v0`` (1843 items), and the same with a choice-model user,
    ``sb3_pgra/TutorialsChoice-v0`` and ``sb3_pgra/SoftwareToolsChoice-v0`` (kwarg
    ``item_bias_std``, the per-item bias σ, 0 by default; kwarg ``repeats``, ``"choice"`` by default
    or ``"log"`` for a user whom recommending what they just clicked does not sway); all four take
    ``reward_fraction``, the paper's 0.05 by default, up to 1: every item rewarded by the domain's
    rule, the user and the log unchanged (:func:`~sb3_pgra.envs.click_logs.make_synthetic_recommender`),
    and ``reward="followed"``: 1 per followed recommendation (:class:`NGramRecommenderEnv`), and the synthetic
    catalogue ``sb3_pgra/Catalogue-v0`` (kwarg ``n_items``, 10^6 by default). Idempotent.
    """
    entry_point = "sb3_pgra.envs.maze:MazeEnv"
    if "sb3_pgra/Maze-v0" in gym.registry:
        return
    gym.register("sb3_pgra/Maze-v0", entry_point=entry_point, max_episode_steps=MAZE_MAX_EPISODE_STEPS)
    for n_actuators in (4, 8, 12, 16, 20, 24):
        gym.register(
            f"sb3_pgra/Maze{n_actuators}-v0",
            entry_point=entry_point,
            max_episode_steps=MAZE_MAX_EPISODE_STEPS,
            kwargs={"n_actuators": n_actuators},
        )
    for domain in ("Tutorials", "SoftwareTools"):  # the env truncates at its own max_steps
        for suffix, response in (("", "boost"), ("Choice", "choice")):
            gym.register(
                f"sb3_pgra/{domain}{suffix}-v0",
                entry_point="sb3_pgra.envs:make_synthetic_recommender",  # through __getattr__: the recsys hint
                kwargs={"domain": domain, "response": response},
            )
    gym.register("sb3_pgra/Catalogue-v0", entry_point="sb3_pgra.envs:make_catalogue_recommender")


__all__ = [
    "BoostResponse",
    "ChoiceResponse",
    "ClickModel",
    "MazeEnv",
    "NGramModel",
    "NGramRecommenderEnv",
    "NeighbourTransfer",
    "PlannedPolicy",
    "PlanningResult",
    "ResponseModel",
    "build_click_model",
    "make_catalogue_recommender",
    "make_synthetic_recommender",
    "neighbour_transfer",
    "plan_recommender",
    "register_envs",
    "synthetic_click_log",
    "synthetic_item_features",
    "synthetic_item_structure",
]
