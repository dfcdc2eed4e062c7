"""Envision-Verify-Act: one ω-EVA control decision (paper Sec. 3.6, Algorithm 2).

:meth:`Eva.act` runs the four phases of a decision and returns a :class:`Decision`:

1. current: c_t from the world model with a dummy zero-action input;
2. proposal: a^0 from S Euler steps of the flow policy;
3. imagination (envision): I_f_hat = W(I_c, a^0), the latent consequence of the proposal;
4. refinement (verify): a_hat = R(c_t, I_f_hat, a^0).

``future_for`` replaces the future the refiner reads (the Verify step's test-time interventions,
``eva_lab.futures``): the proposal and its imagination are computed as always, the substitute is
handed to the refiner in their place, and the refinement the imagination would have given is kept
beside it (:attr:`Decision.default_refined`), so an intervention is compared with the default on the
same decision.

``rounds > 1`` continues with iterative imagination-refinement (paper Sec. 5, "Future
directions"): round r imagines the chunk refined in round r - 1 and refines it again.

Two paths compute the same actions. The fast path (default) runs the world model's current
branch once (:meth:`WorldModel.encode_current`), imagines against its cached keys/values
(:meth:`WorldModel.imagine`) and computes the policy's cross-attention keys/values once per
decision (:meth:`FlowPolicy.condition`). The naive path is the paper read literally: a full
world-model pass for c_t, K/V recomputed at every Euler step and a second full pass to imagine.

The imagination may use a different world model than the one that gives c_t
(``imagine_world_model``; the ``wm-stage1`` variant of Sec. 4.3 and App. A imagines with the
Stage 1 WM). c_t -- the policy's and the refiner's current-state input -- always comes from
``world_model``. All actions are normalised; (de)normalisation lives outside the model.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.refiner import Refiner
from eva_lab.model.world_model import CurrentState, WorldModel
from eva_lab.validate import choice, flag, int_at_least, positive_int

Mode = Literal["refined", "proposal"]
FutureFor = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``future_for(proposal (B,H,d_a), imagined (B,N,d_v)) -> (B,N,d_v)``: the future the refiner reads instead."""
PHASES: tuple[str, ...] = ("current", "proposal", "imagination", "refinement", "total")
"""Keys of :attr:`Decision.timings_ms`."""


@dataclass
class Decision:
    """Everything one decision computed; the currency of probes, dashboards and reports.

    ``proposal_future`` is I_f_hat imagined for the proposal (B,N,d_v), computed only when the
    decision needs it -- a refinement whose refiner reads the future -- or when asked for
    (``act(imagine=True)``: probes and dashboards show it); otherwise ``None``, so a proposal-mode
    decision and a refiner without its future branch do, and time, only their own work.
    ``refined`` is the first round's refined chunk (``None`` when no refinement ran);
    ``rounds`` holds ``(future, refined)`` of every further round; ``executed`` is the chunk
    to act on: the proposal in ``"proposal"`` mode, the last refined chunk otherwise.
    ``timings_ms`` are wall-clock milliseconds per phase (``PHASES``), summed over rounds, plus
    ``future`` (the time to produce a substituted future) when ``act(future_for=...)`` gave one.
    ``future`` is what the first refinement read: ``proposal_future`` unless substituted; then
    ``default_refined`` is the refinement of the same proposal from ``proposal_future``.
    """

    c_t: torch.Tensor
    proposal: torch.Tensor
    proposal_future: torch.Tensor | None
    refined: torch.Tensor | None
    rounds: list[tuple[torch.Tensor | None, torch.Tensor]]
    executed: torch.Tensor
    mode: Mode
    steps: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    future: torch.Tensor | None = None
    default_refined: torch.Tensor | None = None

    @property
    def substituted(self) -> bool:
        """Whether the refiner read a future other than the imagination (``act(future_for=...)``)."""
        return self.default_refined is not None


class _Clock:
    """Accumulates wall time per phase; synchronises CUDA so queued kernels are counted."""

    def __init__(self, device: torch.device):
        self.device = device
        self.ms = {name: 0.0 for name in PHASES}

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        self._sync()
        start = time.perf_counter()
        yield
        self._sync()
        self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - start) * 1e3


class Eva(nn.Module):
    """The ω-EVA policy: world model W, flow policy pi and (after Stage 3) refiner R."""

    world_model: WorldModel
    policy: FlowPolicy
    refiner: Refiner | None
    imagine_world_model: WorldModel | None

    def __init__(self, config: EvaConfig):
        super().__init__()
        self._attach(config, WorldModel(config), FlowPolicy(config), Refiner(config), None)

    @classmethod
    def from_modules(
        cls,
        config: EvaConfig,
        world_model: WorldModel,
        policy: FlowPolicy,
        refiner: Refiner | None = None,
        imagine_world_model: WorldModel | None = None,
    ) -> Eva:
        """Assemble trained modules; ``refiner=None`` is a Stage 2 policy (``mode="proposal"`` only).

        ``imagine_world_model`` imagines the proposal's future instead of ``world_model`` (e.g.
        the Stage 1 WM); ``None`` or ``world_model`` itself means the same model does both.
        """
        eva = cls.__new__(cls)
        nn.Module.__init__(eva)
        eva._attach(config, world_model, policy, refiner, imagine_world_model)
        return eva

    def _attach(
        self,
        config: EvaConfig,
        world_model: WorldModel,
        policy: FlowPolicy,
        refiner: Refiner | None,
        imagine_world_model: WorldModel | None,
    ) -> None:
        _check_module("world_model", world_model, WorldModel, config)
        _check_module("policy", policy, FlowPolicy, config)
        if refiner is not None:
            _check_module("refiner", refiner, Refiner, config)
        if imagine_world_model is not None:
            _check_module("imagine_world_model", imagine_world_model, WorldModel, config)
        for name, module in (("policy", policy), ("refiner", refiner)):
            if module is not None and module.context_dim != world_model.dim:
                raise ValueError(
                    f"{name} expects c_t of width {module.context_dim}, but world_model gives width {world_model.dim}"
                )
        self.config = config
        self.world_model = world_model
        self.policy = policy
        self.refiner = refiner
        self.imagine_world_model = None if imagine_world_model is world_model else imagine_world_model

    @property
    def imaginer(self) -> WorldModel:
        """The world model that imagines futures: ``imagine_world_model`` if set, else ``world_model``."""
        return self.imagine_world_model if self.imagine_world_model is not None else self.world_model

    @torch.no_grad()
    def act(
        self,
        features: torch.Tensor,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        steps: int | None = None,
        rounds: int = 1,
        mode: Mode = "refined",
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        fast: bool = True,
        refine: bool = False,
        imagine: bool = False,
        future_for: FutureFor | None = None,
    ) -> Decision:
        """One Envision-Verify-Act decision for features I_c (B,N,d_v) and text (B,L,d_t) + mask (B,L).

        ``steps`` Euler steps (default ``config.policy.euler_steps``; 0 = the noise itself)
        from ``noise`` (B,H,d_a) or fresh N(0, I) noise drawn with ``generator``.
        ``mode="refined"`` executes the (last) refined chunk; ``mode="proposal"`` executes
        the proposal and refines only when ``refine=True``. ``rounds`` >= 1 imagine->refine
        rounds. ``fast=False`` runs the naive reference path (same actions for the same noise).
        ``imagine=True`` imagines the proposal's future even when the decision does not read it.
        ``future_for`` substitutes the refiner's future input (module docstring; one round only).
        """
        steps = self._check_request(steps, rounds, mode, refine)
        refining = mode == "refined" or refine
        flag("imagine", imagine)
        self._check_substitute(future_for, refining, rounds)
        imagining = imagine or future_for is not None or (refining and self.refiner.use_future)
        clock = _Clock(self.policy.head.weight.device)
        with clock.phase("total"):
            with clock.phase("current"):
                c_t, current = self._current(features, fast)
            with clock.phase("proposal"):
                proposal = self._propose(c_t, text, text_mask, steps, noise, generator, fast)
            imagined_state, proposal_future = None, None
            if imagining:
                with clock.phase("imagination"):
                    imagined_state = self._imagination_state(features, current, fast)
                    proposal_future = self._imagine(features, imagined_state, proposal)
            refined, later_rounds, future, default_refined = None, [], proposal_future, None
            if future_for is not None:
                with clock.phase("future"):
                    future = self._substitute(future_for, proposal, proposal_future)
                with clock.phase("refinement"):
                    default_refined = self.refiner(c_t, proposal_future, proposal)
            if refining:
                refined, later_rounds = self._refine_rounds(
                    clock, features, imagined_state, c_t, future, proposal, rounds
                )
            executed = proposal if mode == "proposal" else (later_rounds[-1][1] if later_rounds else refined)
        return Decision(
            c_t=c_t,
            proposal=proposal,
            proposal_future=proposal_future,
            refined=refined,
            rounds=later_rounds,
            executed=executed,
            mode=mode,
            steps=steps,
            timings_ms=clock.ms,
            future=future,
            default_refined=default_refined,
        )

    # -- the phases of act -----------------------------------------------------------------
    def _check_request(self, steps: int | None, rounds: int, mode: Mode, refine: bool) -> int:
        """Validate :meth:`act`'s options; returns S (``steps`` or the config's Euler steps)."""
        steps = self.config.policy.euler_steps if steps is None else steps
        steps = int_at_least("steps", steps, 0, "an integer >= 0 (S Euler steps)")
        choice("mode", mode, ("refined", "proposal"))
        positive_int("rounds", rounds)
        refining = mode == "refined" or refine
        if refining and self.refiner is None:
            raise ValueError(
                f"mode={mode!r} with refine={refine} needs a refiner, but this Eva has none (a Stage 2 policy): "
                "use mode='proposal'"
            )
        if rounds > 1 and not refining:
            raise ValueError(f"rounds={rounds} needs refinement; with mode='proposal' pass refine=True or rounds=1")
        return steps

    def _check_substitute(self, future_for: FutureFor | None, refining: bool, rounds: int) -> None:
        """A substituted future needs one refinement by a refiner that reads the future."""
        if future_for is None:
            return
        if not callable(future_for):
            raise ValueError(f"future_for must be a callable (proposal, imagined) -> future, got {future_for!r}")
        if not refining:
            raise ValueError("future_for replaces the refiner's future input, but this decision does not refine")
        if not self.refiner.use_future:
            raise ValueError("future_for needs a refiner that reads the future; this one has no future branch")
        if rounds != 1:
            raise ValueError(f"future_for replaces the first round's future only; use rounds=1, not {rounds}")

    def _substitute(self, future_for: FutureFor, proposal: torch.Tensor, imagined: torch.Tensor) -> torch.Tensor:
        """``future_for``'s future, checked to have the imagination's shape, on its device and dtype."""
        future = future_for(proposal, imagined)
        if not isinstance(future, torch.Tensor) or future.shape != imagined.shape:
            got = tuple(future.shape) if isinstance(future, torch.Tensor) else type(future).__name__
            raise ValueError(f"future_for must return a future of shape {tuple(imagined.shape)}, got {got}")
        return future.to(device=imagined.device, dtype=imagined.dtype)

    def _current(self, features: torch.Tensor, fast: bool) -> tuple[torch.Tensor, CurrentState | None]:
        """Phase 1: c_t, and the cached current state on the fast path (``None`` on the naive one)."""
        if fast:
            current = self.world_model.encode_current(features)
            return current.c_t, current
        return self.world_model(features, self.world_model.dummy_actions(features.shape[0]))[1], None

    def _propose(
        self,
        c_t: torch.Tensor,
        text: torch.Tensor,
        text_mask: torch.Tensor,
        steps: int,
        noise: torch.Tensor | None,
        generator: torch.Generator | None,
        fast: bool,
    ) -> torch.Tensor:
        """Phase 2: the proposal a^0 from S Euler steps of the flow policy."""
        if fast:
            return self.policy.sample(self.policy.condition(c_t, text, text_mask), steps, noise, generator)
        return self.policy.sample_naive(c_t, text, text_mask, steps, noise, generator)

    def _imagination_state(
        self, features: torch.Tensor, current: CurrentState | None, fast: bool
    ) -> CurrentState | None:
        """The imaginer's cached current state (fast path; ``None``: imagine with full joint passes)."""
        if not fast:
            return None
        if self.imagine_world_model is None:
            return current
        return self.imagine_world_model.encode_current(features)

    def _refine_rounds(
        self,
        clock: _Clock,
        features: torch.Tensor,
        imagined_state: CurrentState | None,
        c_t: torch.Tensor,
        proposal_future: torch.Tensor | None,
        proposal: torch.Tensor,
        rounds: int,
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor | None, torch.Tensor]]]:
        """Phase 4 (and further rounds): the first refined chunk and ``(future, refined)`` of each later round."""
        with clock.phase("refinement"):
            refined = self.refiner(c_t, proposal_future, proposal)
        previous, later_rounds = refined, []
        for _ in range(rounds - 1):
            future = None
            if self.refiner.use_future:
                with clock.phase("imagination"):
                    future = self._imagine(features, imagined_state, previous)
            with clock.phase("refinement"):
                previous = self.refiner(c_t, future, previous)
            later_rounds.append((future, previous))
        return refined, later_rounds

    def _imagine(self, features: torch.Tensor, state: CurrentState | None, actions: torch.Tensor) -> torch.Tensor:
        """I_f_hat for ``actions``: against a cached current state (fast) or a full joint pass (naive)."""
        if state is not None:
            return self.imaginer.imagine(state, actions)
        return self.imaginer(features, actions)[0]


def _check_module(name: str, module: nn.Module, cls: type, config: EvaConfig) -> None:
    """``module`` is a ``cls`` built for the config's token count N, horizon H and action dim d_a."""
    if not isinstance(module, cls):
        raise ValueError(f"{name} must be a {cls.__name__}, got {type(module).__name__}")
    got = (module.num_tokens, module.horizon, module.action_dim)
    want = (config.vision.num_tokens, config.action.horizon, config.action.dim)
    if got != want:
        raise ValueError(f"{name} was built for (N, H, d_a) = {got}; config {config.name!r} expects {want}")
