"""What an export reads: a model with one subject's shape and poses (from a fit result, a
project subject, or a bare model). Shared by engine.files.project and engine.files.export.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.result import FitResult
from handstudio.engine.model.hand_model import HandModel


@dataclass(frozen=True, eq=False)
class ExportSource:
    """A model with a subject's shape and poses, as the exporters need them.

    thetas (F, D) or None (rest pose only); init_thetas (F, D) or None; sources F names;
    distances F x (N_f,) residuals (m) or None; report dict; name: a label for messages.
    """

    model: HandModel
    beta: np.ndarray
    thetas: np.ndarray | None = None
    init_thetas: np.ndarray | None = None
    sources: tuple = ()
    distances: list | None = None
    report: dict | None = None
    name: str = ""

    @property
    def n_frames(self) -> int:
        return 0 if self.thetas is None else int(len(self.thetas))

    def theta(self, frame: int | None):
        """Pose of frame `frame` (D,), or None for frame None. HandStudioError if out of range."""
        if frame is None:
            return None
        if self.thetas is None or self.n_frames == 0:
            raise HandStudioError(f"{self.name or 'input'}: has no fitted poses (use --rest)")
        if not isinstance(frame, (int, np.integer)) or not 0 <= frame < self.n_frames:
            raise HandStudioError(f"{self.name or 'input'}: frame {frame} does not exist "
                                  f"(it has frames 0..{self.n_frames - 1})")
        return np.asarray(self.thetas[int(frame)], float)


def source_from_result(res: FitResult, name: str = "") -> ExportSource:
    return ExportSource(model=res.model, beta=np.asarray(res.beta, float),
                        thetas=np.asarray(res.thetas, float),
                        init_thetas=np.asarray(res.init_thetas, float),
                        sources=tuple(res.sources), distances=list(res.distances),
                        report=dict(res.report), name=name)
