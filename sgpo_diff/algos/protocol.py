"""The contract between the training loop and an update rule (``train.py`` calls exactly these, in this order).

Per epoch: the rollout executes the ``executed`` actions of ``corrector(obs, a, c_step) -> CorrectionRecord`` (None:
the clip to the action box; the record goes into the buffer and the batch), then the loop calls ``update(batch)``
(the policy), ``fit_models(buf)`` (auxiliary models on the epoch's data, e.g. SGPO's look-ahead networks,
Algorithm 2 line 12; ``{}`` when there are none) and logs the stats named in ``columns`` (progress.csv columns of
this rule beyond the loop's own). Before the first env step of a new run it calls
``pretrain(normalizer)`` (RRL's offline phase; None when there is none). ``state_dict``/``load_state_dict`` make
resume exact.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from sgpo_diff.buffer import Batch, RolloutBuffer
from sgpo_diff.correction import ActionCorrector
from sgpo_diff.nn import ObsNormalizer


@runtime_checkable
class UpdateRule(Protocol):
    columns: tuple[str, ...]
    corrector: ActionCorrector | None

    def update(self, batch: Batch) -> dict[str, float]: ...

    def fit_models(self, buf: RolloutBuffer) -> dict[str, float]: ...

    def pretrain(self, normalizer: ObsNormalizer) -> dict[str, float] | None: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


class NoExtras:
    """The optional parts of the contract, for rules that have none: no correction step, no auxiliary models,
    no offline phase, no columns of their own."""

    columns: tuple[str, ...] = ()
    corrector: ActionCorrector | None = None

    def fit_models(self, buf: RolloutBuffer) -> dict[str, float]:
        return {}

    def pretrain(self, normalizer: ObsNormalizer) -> dict[str, float] | None:
        return None
