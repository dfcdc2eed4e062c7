"""What a dashboard decision is measured by: its refinement, its executed prefix's consequence, its oracle error.

After each decision the session records what the dashboard plots (paper Sec. 5, "compare its
imagined consequence with the observed outcome"):

* ``refinement_size`` -- ||a_refined - a_proposal||_2 over the whole chunk, in the normalised
  action space the model works in;
* ``consequence_error`` -- the mean squared difference between the world model's imagination
  of the *executed prefix* (``EvaAgent.imagine_prefix``: the chunk's first K actions, the rest
  padded with the stationary action exactly as in Stage 1) and the encoder features actually
  observed K steps later. A t+H imagination is never compared with a t+K observation
  (docs/architecture.md, "Horizon of an imagination"); ``persistence_error`` is the same
  distance for "nothing moves" (I_t itself), the baseline an imagination has to beat;
* ``oracle_error`` -- the mean squared difference between the world model's t+H imagination of
  the proposal (``Decision.proposal_future``, what the refiner reads by default) and the features
  of the proposal's true consequence o_{t+H}: the proposal's whole chunk executed in a branch of
  the simulator (``DecisionLoop(query_oracle=True)``, ``eva_lab.futures.true_consequence``), which
  leaves the episode exactly as it was; ``oracle_persistence`` is the same distance for I_t;
* ``substitution_change`` -- ||a_refined - a_default||_2 when the refiner read another future than
  its imagination (``AgentDecision.substitution_change``).

The executed prefix's consequence (:class:`Consequence`: each chunk's prefix imagined, the
consequence and persistence errors) costs one world-model pass over the chunks, so it is measured
on first request: at once while ``Session.measure_consequence`` is set (the dashboard sets it while
its consequence plot is switched on), else when something reads it (the recorder, the decoded
imaginations, a later switch-on of the plot). Measured then or now, the values are the same bit for
bit: the same world-model call on the same features, chunks and observation.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from dashboards.episodes import DecisionRecord, Frame
from eva_lab.futures import feature_mse
from eva_lab.loop import DecisionSettings


class Consequence:
    """The executed prefix's consequence of one decision, measured on first request (module docstring).

    ``features`` are I_t ``(N, d_v)`` of the frame decided on, ``chunks`` the raw ``(H, d_a)`` chunks
    by name, ``executed`` the one whose first ``executed_steps`` actions ran, ``observed`` the
    features of the frame they led to (None: nothing observed, e.g. at the end of a demonstration).
    """

    def __init__(
        self,
        agent,
        features: torch.Tensor,
        chunks: dict[str, np.ndarray],
        executed: str,
        executed_steps: int,
        observed: torch.Tensor | None,
    ) -> None:
        self._agent, self._features, self._chunks = agent, features, chunks
        self._executed, self._steps, self._observed = executed, executed_steps, observed

    @functools.cached_property
    def imagined(self) -> dict[str, torch.Tensor]:
        """The world model's features ``(N, d_v)`` of each chunk truncated to the executed prefix."""
        names = list(self._chunks)
        futures = self._agent.imagine_prefix(self._features, [self._chunks[name] for name in names], self._steps)
        return dict(zip(names, futures))

    @functools.cached_property
    def error(self) -> float | None:
        """``feature_mse`` of the executed chunk's imagination and the observed features (None: unobserved)."""
        if self._observed is None or self._executed not in self._chunks:
            return None
        return float(feature_mse(self.imagined[self._executed], self._observed))

    @functools.cached_property
    def persistence(self) -> float | None:
        """The same distance for I_t itself ("nothing moves"); None where :attr:`error` is."""
        if self._observed is None or self._executed not in self._chunks:
            return None
        return float(feature_mse(self._features, self._observed))

    @property
    def measured(self) -> bool:
        """Whether the prefixes were imagined already (the world model has run for this decision)."""
        return "imagined" in self.__dict__

    def measure(self) -> Consequence:
        """Measure everything now (it is kept); returns itself."""
        _ = self.error, self.persistence, self.imagined
        return self


def decision_record(
    agent,
    decision,
    chunks: dict[str, np.ndarray],
    executed: str,
    executed_steps: int,
    start: Frame,
    observed: torch.Tensor | None,
    settings: DecisionSettings,
    index: int,
) -> DecisionRecord:
    """Decision ``index``, made at frame ``start``, with its chunks and its consequence (measured on request)."""
    model = decision.decision
    refinement = None
    if model.refined is not None:
        refinement = float(torch.linalg.vector_norm((model.refined - model.proposal).float()))
    return DecisionRecord(
        index=index,
        step=start.step,
        ee_start=np.asarray(start.ee_pos, dtype=np.float64),
        chunks=chunks,
        executed=executed,
        executed_steps=executed_steps,
        features=decision.features,
        observed=observed,
        refinement_size=refinement,
        consequence=Consequence(agent, decision.features, chunks, executed, executed_steps, observed),
        timings_ms={**model.timings_ms, "encode": decision.encode_ms},
        settings=settings,
        substitution_change=decision.substitution_change,
    )


def measure_oracle(agent, record: DecisionRecord, decision, true_future: torch.Tensor) -> None:
    """Fill ``record``'s oracle fields: the proposal's t+H imagination and I_t against its true consequence.

    The imagination is the decision's own (``Decision.proposal_future``); a decision that did
    not imagine the proposal (a refiner without a future branch) has it imagined here for the
    whole chunk, the same world-model call without padding.
    """
    imagined = decision.decision.proposal_future
    if imagined is None:
        horizon = agent.config.action.horizon
        imagined = agent.imagine_prefix(record.features, [record.chunks["proposal"]], horizon)[0]
    else:
        imagined = imagined[0].detach().cpu()
    true_future = true_future.detach().cpu()
    record.proposal_future, record.true_future = imagined, true_future
    record.oracle_error = float(feature_mse(imagined, true_future))
    record.oracle_persistence = float(feature_mse(record.features, true_future))
