"""Every Python block of the README runs as written, each in a fresh process, so the README cannot rot."""

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"

# Run before each block, which itself stays unedited: every learn() is cut to BUDGET env steps and
# the initial phase to 4,000 random steps and 2 epochs. What the block shows stays the same.
SHORT_BUDGETS = """
import stable_baselines3.common.off_policy_algorithm as off_policy
import stable_baselines3.common.on_policy_algorithm as on_policy
import sb3_pgra.callbacks as callbacks
import sb3_pgra.initial_phase as initial_phase

BUDGET = 2_000


def cut(learn):
    def short_learn(self, total_timesteps, *args, **kwargs):
        return learn(self, min(total_timesteps, BUDGET), *args, **kwargs)

    return short_learn


on_policy.OnPolicyAlgorithm.learn = cut(on_policy.OnPolicyAlgorithm.learn)
off_policy.OffPolicyAlgorithm.learn = cut(off_policy.OffPolicyAlgorithm.learn)
initial_phase.auto_initial_phase_steps = lambda n_actions, feature_rows=False: 4_000
init = callbacks.ActionRepresentationCallback.__init__


def short_init(self, *args, **kwargs):
    init(self, *args, **kwargs)
    self.max_initial_epochs = min(self.max_initial_epochs, 2)


callbacks.ActionRepresentationCallback.__init__ = short_init
"""


def python_blocks(text: str) -> list[tuple[str, bool]]:
    """
    :return: The README's ```python blocks, list-item indentation removed, in order, each with
        whether an ``<!-- integration -->`` line comes right before it (a block too slow for the
        fast suite: it runs in the integration step)
    """
    pattern = r"^(<!-- integration -->\n)?( *)```python\n(.*?)^\2```"
    return [(textwrap.dedent(match.group(3)), bool(match.group(1))) for match in re.finditer(pattern, text, re.S | re.M)]


BLOCKS = python_blocks(README.read_text(encoding="utf-8"))


def test_the_readme_has_its_snippets():
    assert len(BLOCKS) >= 3 and all("import" in block for block, _ in BLOCKS)  # each one is self-contained
    assert sum(slow for _, slow in BLOCKS) <= 2  # the fast suite runs the others


@pytest.mark.parametrize(
    "block",
    [
        pytest.param(block, id=f"block{index}", marks=[pytest.mark.integration] if slow else [])
        for index, (block, slow) in enumerate(BLOCKS)
    ],
)
def test_readme_block_runs_as_written(block, tmp_path):
    # The recommender blocks read the user's clicks.csv and write a synthetic one when there is none.
    done = subprocess.run(
        [sys.executable, "-c", SHORT_BUDGETS + "\n" + block], cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, f"stdout:\n{done.stdout}\nstderr:\n{done.stderr}"


def test_the_short_budgets_reach_every_initial_phase():
    # If the cut missed the phase's size (its function moved), the blocks would run their full phases.
    probe = """
from sb3_pgra.initial_phase import phase_size
for on_policy in (True, False):
    print(phase_size("auto", 4096, False, True, False, on_policy))
"""
    done = subprocess.run([sys.executable, "-c", SHORT_BUDGETS + probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    rounds, fixed = done.stdout.split("\n")[:2]
    assert "max_steps=4000" in rounds and fixed == "4000"
