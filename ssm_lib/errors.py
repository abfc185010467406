"""Errors that name the sample and what to do: the one exception type users see.

The geometry and shape code knows samples, not stages: it raises ``SampleError(sample, problem,
hint)``. The pipeline, which runs a stage's per-sample work, adds the stage
(:meth:`SampleError.in_stage`), so the user reads ``[stage] sample: problem. hint``.
"""

from __future__ import annotations


class SampleError(ValueError):
    """A problem with one sample's data.

    The message reads ``sample: problem. hint``, and ``[stage] sample: problem. hint`` once the
    stage is known, so a cohort run can record it per sample and a person can act on it.
    """

    def __init__(self, sample: str, problem: str, hint: str = "", stage: str = ""):
        self.sample = sample
        self.problem = problem
        self.hint = hint
        self.stage = stage
        text = f"[{stage}] {sample}: {problem}" if stage else f"{sample}: {problem}"
        if hint:
            text += f". {hint}"
        super().__init__(text)

    def in_stage(self, stage: str) -> SampleError:
        """The same error, labelled with ``stage`` (unless it already names one)."""
        if self.stage or not stage:
            return self
        return type(self)(self.sample, self.problem, self.hint, stage)

    def __reduce__(self):  # picklable with its fields (sent back from worker processes)
        return (type(self), (self.sample, self.problem, self.hint, self.stage))


class SampleWarning(UserWarning):
    """Something done to a sample that its owner should know (e.g. only the largest of several
    components was kept); the message reads ``sample: what was done``."""
