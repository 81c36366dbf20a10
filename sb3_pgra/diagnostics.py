"""Measuring the quality of a learned table against a known action structure."""

from __future__ import annotations

import numpy as np


def structure_r2(learned: np.ndarray, reference: np.ndarray) -> float:
    """
    How much of a known action structure a learned table preserves: the R² of the least-squares
    affine map from the learned rows to the reference rows (e.g. the Maze's true displacements),
    pooled over the reference's columns. 1 is a perfect linear correspondence, 0 no better than
    the mean. The paper's Fig. 3, as a number.

    :param learned: ``(n_actions, d)`` learned table
    :param reference: ``(n_actions, k)`` reference features
    :return: R² in ``(-inf, 1]``
    """
    learned = np.asarray(learned, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    if learned.shape[0] != reference.shape[0]:
        raise ValueError(f"Both tables need one row per action: {learned.shape[0]} vs {reference.shape[0]} rows.")
    design = np.hstack([learned, np.ones((len(learned), 1))])
    coefficients, *_ = np.linalg.lstsq(design, reference, rcond=None)
    residual = ((reference - design @ coefficients) ** 2).sum()
    total = ((reference - reference.mean(axis=0)) ** 2).sum()
    return float(1.0 - residual / total)
