"""Errors that name the sample, the stage and what to do: the one exception type users see."""

from __future__ import annotations


class SampleError(ValueError):
    """A problem with one sample's data, raised by a pipeline stage.

    The message always reads ``[stage] sample: problem. hint`` so a cohort run can record it per
    sample and a person can act on it.
    """

    def __init__(self, sample: str, stage: str, problem: str, hint: str = ""):
        self.sample = sample
        self.stage = stage
        self.problem = problem
        self.hint = hint
        text = f"[{stage}] {sample}: {problem}"
        if hint:
            text += f". {hint}"
        super().__init__(text)

    def __reduce__(self):  # picklable with its fields (sent back from worker processes)
        return (type(self), (self.sample, self.stage, self.problem, self.hint))
