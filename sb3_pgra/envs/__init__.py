"""Built-in environments, registered with gymnasium on import of ``sb3_pgra``."""

import gymnasium as gym

from sb3_pgra.envs.maze import MazeEnv

MAZE_MAX_EPISODE_STEPS = 150


def register_envs() -> None:
    """Register ``sb3_pgra/Maze-v0`` (kwarg ``n_actuators``) and ``sb3_pgra/Maze{4,8,12,16}-v0``."""
    entry_point = "sb3_pgra.envs.maze:MazeEnv"
    if "sb3_pgra/Maze-v0" in gym.registry:
        return
    gym.register("sb3_pgra/Maze-v0", entry_point=entry_point, max_episode_steps=MAZE_MAX_EPISODE_STEPS)
    for n_actuators in (4, 8, 12, 16):
        gym.register(
            f"sb3_pgra/Maze{n_actuators}-v0",
            entry_point=entry_point,
            max_episode_steps=MAZE_MAX_EPISODE_STEPS,
            kwargs={"n_actuators": n_actuators},
        )


__all__ = ["MazeEnv", "register_envs"]
