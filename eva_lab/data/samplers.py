"""Stage samplers: the paper's training tuples (Alg. 1) drawn from a list of ``Episode``.

Index set. Every (episode, t) with 0 <= t <= T-2, so at least one future observation exists;
L_t = T-1-t is the number of remaining environment steps. Samples are drawn uniformly over this
set (every frame equally likely) with a seeded ``torch.Generator``.

Chunks. All action chunks have H = ``config.action.horizon`` positions, are padded in RAW space
with the stationary action (paper Sec. 3.3: raw zero for ``delta`` actions, the last kept raw
action repeated for ``absolute`` actions) and then normalised with the run's
``ActionNormalizer``. A chunk that keeps n actions starting at t holds a_t .. a_{t+n-1}; its
``valid`` mask is True on exactly those n positions.

* Stage 1 (Sec. 3.3, variable-horizon conditioning): n ~ U{1, ..., min(H, L_t)}; ``actions``
  keeps n actions, ``future`` is o_{t+n}, ``horizon`` is n.
* Stages 2 and 3 (Sec. 3.4, 3.5): ``actions`` is the full expert chunk a_t .. a_{t+H-1} with
  episode-end padding, ``valid`` True where t+h <= T-1 (min(H, L_t + 1) positions), the mask of
  the refiner's masked L1. Stage 2 adds its world-model term's input: ``wm_actions`` keeps
  n = min(H, L_t) actions -- the longest prefix whose consequence o_{t+n} was observed -- with
  ``future`` = o_{t+n} and ``horizon`` = n. Stage 3 has no world-model target.
* Every batch carries ``current`` o_t, ``episode`` and ``t`` indices, and the instruction
  ``text`` (B, L, d_t) with ``text_mask`` (B, L), padded to the longest instruction in the batch.

Stage 3 beyond the paper, both through :func:`make_sampler`:

* ``labelled`` (:class:`LabelledSampler`, DAgger's aggregated data set): the index set is the
  demonstrations' Stage 3 samples plus every labelled decision d of the on-policy episodes, each
  equally likely. A decision's sample is o_t at t = ``labels.steps[d]`` with ``actions`` the
  expert's chunk from that state (normalised, every position valid); ``labelled`` (B,) says which
  samples are decisions, and ``episode`` indexes demonstrations first, then on-policy episodes.
* ``grounded`` (:class:`GroundedSampler`): the Stage 3 index set times the P cached proposals of
  each frame (p uniform); the batch adds ``proposal`` (the cached normalised chunk), its index
  ``proposal_index`` p and ``true_future`` (its simulated consequence o_{t+H}, float32), from a
  :class:`GroundedSource` (:class:`eva_lab.train.grounded.GroundedFutures`).

``future_pairs`` serves evaluation: for a fixed K it yields every (o_t, chunk truncated to K,
o_{t+K}), so an imagination is always compared with the observation after executing the same
number of actions (docs/architecture.md, "Horizon of an imagination").

All tensors are gathered from flat, precomputed arrays with torch indexing; there is no Python
loop over the batch.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Protocol

import torch

from eva_lab.config import ActionKind, EvaConfig
from eva_lab.data.episodes import Episode
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.validate import is_int, positive_int

Batch = dict[str, torch.Tensor]


class GroundedSource(Protocol):
    """Cached proposals and their true futures per training demonstration."""

    @property
    def samples(self) -> int:
        """P, the proposals cached per frame."""
        ...

    @property
    def identity(self) -> str:
        """The cache's name (a hash of everything its content depends on)."""
        ...

    def for_episode(self, key: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Proposals (T, P, H, d_a) normalised and true futures (T, P, N, d_v) of every frame of demo ``key``."""


class _FlatEpisodes:
    """All episodes concatenated along time, plus each episode's offset, length and text.

    Holds one contiguous float16 copy of the features; frame t of episode e sits at flat
    position ``offset[e] + t``.
    """

    def __init__(self, episodes: Sequence[Episode], config: EvaConfig, normalizer: ActionNormalizer) -> None:
        if not episodes:
            raise ValueError("samplers need at least one episode, got an empty list")
        for episode in episodes:
            episode.check(config)
        if normalizer.dim != config.action.dim:
            raise ValueError(
                f"normaliser has d_a={normalizer.dim}; config {config.name!r} expects action.dim={config.action.dim}"
            )
        self.horizon = config.action.horizon
        self.kind: ActionKind = config.action.kind
        self.normalizer = normalizer
        lengths = torch.tensor([e.length for e in episodes], dtype=torch.long)
        self.offset = torch.cumsum(lengths, 0) - lengths
        self.length = lengths
        self.features = torch.cat([e.features for e in episodes])
        self.actions = torch.cat([e.actions for e in episodes])
        # Text: one padded row per episode, cropped per batch to the batch's longest instruction.
        self.text_length = torch.tensor([int(e.text_mask.nonzero().max()) + 1 for e in episodes], dtype=torch.long)
        width = int(self.text_length.max())
        self.text = torch.zeros(len(episodes), width, config.text.dim, dtype=torch.float16)
        self.text_mask = torch.zeros(len(episodes), width, dtype=torch.bool)
        for i, (episode, n) in enumerate(zip(episodes, self.text_length.tolist())):
            self.text[i, :n] = episode.text_tokens[:n]
            self.text_mask[i, :n] = episode.text_mask[:n]

    def pairs(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(episode, t) of every frame with t + k <= T-1, in episode-then-time order."""
        count = (self.length - k).clamp(min=0)
        episode = torch.repeat_interleave(torch.arange(len(self.length)), count)
        t = torch.arange(len(episode)) - (torch.cumsum(count, 0) - count)[episode]
        return episode, t

    def positions(self, episode: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.offset[episode] + t

    def frames(self, position: torch.Tensor) -> torch.Tensor:
        """Features (B, N, d_v) float32 at flat ``position`` (index_select: ~5x faster than ``[]``)."""
        return self.features.index_select(0, position).float()

    def chunk(self, position: torch.Tensor, keep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised chunks keeping ``keep`` (B,) actions from flat ``position`` (B,), and their mask.

        Positions h >= keep are the stationary action computed in raw space: for ``absolute``
        the gather index is clamped to the last kept action, which is exactly the value held.
        """
        h = torch.arange(self.horizon)
        valid = h[None, :] < keep[:, None]
        raw = self.actions[position[:, None] + torch.minimum(h[None, :], keep[:, None] - 1)]
        chunk = torch.where(
            valid[..., None], self.normalizer.normalize(raw), self.normalizer.stationary(self.kind, raw)
        )
        return chunk, valid

    def text_batch(self, episode: torch.Tensor) -> Batch:
        width = int(self.text_length[episode].max())
        return {
            "text": self.text[:, :width].index_select(0, episode).float(),
            "text_mask": self.text_mask[:, :width].index_select(0, episode),
        }


class Sampler:
    """Seeded batch sampler for one training stage (see module docstring for the batch keys)."""

    def __init__(
        self, stage: int, episodes: Sequence[Episode], config: EvaConfig, normalizer: ActionNormalizer, seed: int
    ) -> None:
        if stage not in (1, 2, 3):
            raise ValueError(f"stage must be 1, 2 or 3, got {stage!r}")
        self.stage = stage
        self.data = _FlatEpisodes(episodes, config, normalizer)
        self.episode, self.t = self.data.pairs(1)  # the index set: t in 0..T-2
        if len(self.episode) == 0:
            raise ValueError(
                f"no training sample: all {len(episodes)} episode(s) have fewer than 2 frames; "
                "expected T >= 2 somewhere"
            )
        self.remaining = self.data.length[self.episode] - 1 - self.t
        self.generator = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        """Size of the index set (number of distinct (episode, t))."""
        return len(self.episode)

    def sample(self, batch_size: int) -> Batch:
        """A batch of ``batch_size`` samples drawn uniformly (with replacement) from the index set."""
        batch_size = positive_int("batch_size", batch_size)
        return self._batch(torch.randint(len(self), (batch_size,), generator=self.generator))

    def _batch(self, pick: torch.Tensor) -> Batch:
        """The batch of index-set entries ``pick`` (B,)."""
        batch_size = len(pick)
        episode, t, remaining = self.episode[pick], self.t[pick], self.remaining[pick]
        position = self.data.positions(episode, t)
        horizon = self.data.horizon
        batch: Batch = {"episode": episode, "t": t, "current": self.data.frames(position)}
        if self.stage == 1:
            # n ~ U{1..min(H, L_t)}: a 62-bit integer draw modulo the bound (bias below H / 2^62).
            bound = remaining.clamp(max=horizon)
            n = torch.randint(2**62, (batch_size,), generator=self.generator) % bound + 1
            batch["actions"], batch["valid"] = self.data.chunk(position, n)
            batch["future"] = self.data.frames(position + n)
            batch["horizon"] = n
        else:
            batch["actions"], batch["valid"] = self.data.chunk(position, (remaining + 1).clamp(max=horizon))
            if self.stage == 2:
                n = remaining.clamp(max=horizon)
                batch["wm_actions"], _ = self.data.chunk(position, n)
                batch["future"] = self.data.frames(position + n)
                batch["horizon"] = n
        batch.update(self.data.text_batch(episode))
        return batch


class LabelledSampler(Sampler):
    """Stage 3 on demonstrations plus expert-labelled on-policy decisions, uniform over both.

    See the module docstring. The on-policy episodes' own actions (what was executed) are never
    a target: only their labels are.
    """

    def __init__(
        self,
        episodes: Sequence[Episode],
        labelled: Sequence[Episode],
        config: EvaConfig,
        normalizer: ActionNormalizer,
        seed: int,
    ) -> None:
        unlabelled = [e.key for e in labelled if e.labels is None]
        if not labelled or unlabelled:
            raise ValueError(
                f"labelled episodes must be a non-empty list of on-policy episodes with expert labels; "
                f"got {len(labelled)}, without labels: {unlabelled[:5]}"
            )
        super().__init__(3, [*episodes, *labelled], config, normalizer, seed)
        demos = self.episode < len(episodes)
        self.demo_samples = int(demos.sum())
        if self.demo_samples == 0:
            raise ValueError("no demonstration sample: every demonstration has fewer than 2 frames")
        steps = [torch.from_numpy(e.labels.steps) for e in labelled]
        self.decisions = sum(len(e.labels) for e in labelled)
        counts = torch.tensor([len(x) for x in steps])
        owner = torch.repeat_interleave(torch.arange(len(labelled)) + len(episodes), counts)
        self.episode = torch.cat([self.episode[demos], owner])
        self.t = torch.cat([self.t[demos], torch.cat(steps)])
        # keep = 1 for a decision: its demonstration-style chunk (replaced below) stays inside its episode
        self.remaining = torch.cat([self.remaining[demos], torch.zeros(self.decisions, dtype=torch.long)])
        raw = torch.cat([torch.from_numpy(e.labels.expert_actions) for e in labelled])
        self.expert = normalizer.normalize(raw)

    def _batch(self, pick: torch.Tensor) -> Batch:
        batch = super()._batch(pick)
        labelled = pick >= self.demo_samples
        expert = self.expert[(pick - self.demo_samples).clamp(min=0)]
        batch["actions"] = torch.where(labelled[:, None, None], expert, batch["actions"])
        batch["valid"] = batch["valid"] | labelled[:, None]
        batch["labelled"] = labelled
        return batch


class GroundedSampler(Sampler):
    """Stage 3 with cached proposals and their true futures (see the module docstring)."""

    def __init__(
        self,
        episodes: Sequence[Episode],
        grounded: GroundedSource,
        config: EvaConfig,
        normalizer: ActionNormalizer,
        seed: int,
    ) -> None:
        super().__init__(3, episodes, config, normalizer, seed)
        self.samples = positive_int("grounded.samples", grounded.samples)
        proposals, futures = zip(*(self._cached(grounded, e, config) for e in episodes))
        self.proposals = torch.cat(proposals)
        self.futures = torch.cat(futures)

    def _cached(
        self, grounded: GroundedSource, episode: Episode, config: EvaConfig
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Episode ``episode``'s cached proposals and futures, checked against its length and ``config``."""
        proposals, futures = grounded.for_episode(episode.key)
        frames = (episode.length, self.samples)
        shapes = {
            "proposals": (tuple(proposals.shape), (*frames, config.action.horizon, config.action.dim)),
            "futures": (tuple(futures.shape), (*frames, *episode.features.shape[1:])),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise ValueError(
                    f"grounded {name} of episode {episode.key!r} have shape {got}; expected {want} "
                    "(T frames x P samples); recompute them for this run's demonstrations"
                )
        return proposals.float(), futures.to(torch.float16)

    def sample(self, batch_size: int) -> Batch:
        """``batch_size`` draws, uniform over (index-set entry, cached proposal p)."""
        batch_size = positive_int("batch_size", batch_size)
        pick = torch.randint(len(self) * self.samples, (batch_size,), generator=self.generator)
        entry, p = pick // self.samples, pick % self.samples
        batch = self._batch(entry)
        position = self.data.positions(batch["episode"], batch["t"])
        batch["proposal"], batch["proposal_index"] = self.proposals[position, p], p
        batch["true_future"] = self.futures[position, p].float()
        return batch


def make_sampler(
    stage: int,
    episodes: Sequence[Episode],
    config: EvaConfig,
    normalizer: ActionNormalizer,
    seed: int,
    labelled: Sequence[Episode] = (),
    grounded: GroundedSource | None = None,
) -> Sampler:
    """The sampler for training ``stage`` (1, 2 or 3), seeded for reproducible batches.

    Stage 3 only: ``labelled`` on-policy episodes join the demonstrations
    (:class:`LabelledSampler`), or ``grounded`` supplies cached proposals and true futures
    (:class:`GroundedSampler`); without either, the paper's sampler.
    """
    extras = [name for name, given in (("labelled", bool(labelled)), ("grounded", grounded is not None)) if given]
    if extras and stage != 3:
        raise ValueError(f"{' and '.join(extras)} data are for the Stage 3 sampler only, got stage {stage!r}")
    if len(extras) == 2:
        raise ValueError("labelled and grounded data do not combine (grounded futures exist for demonstrations only)")
    if labelled:
        return LabelledSampler(episodes, labelled, config, normalizer, seed)
    if grounded is not None:
        return GroundedSampler(episodes, grounded, config, normalizer, seed)
    return Sampler(stage, episodes, config, normalizer, seed)


def future_pairs(
    episodes: Sequence[Episode], k: int, config: EvaConfig, normalizer: ActionNormalizer, batch_size: int = 256
) -> Iterator[Batch]:
    """Every (episode, t) with t + k <= T-1, in episode-then-time order, in batches.

    Each batch has ``current`` o_t, ``actions`` the chunk keeping the first k expert actions
    (padded as in Stage 1, normalised), ``valid``, ``future`` o_{t+k}, ``horizon`` (= k),
    ``episode``, ``t`` and the instruction ``text`` / ``text_mask``. Arguments are checked
    when called, not when the first batch is drawn.
    """
    horizon = config.action.horizon
    if not (is_int(k) and 1 <= k <= horizon):
        raise ValueError(f"k must be an integer in 1..H={horizon}, got {k!r}")
    positive_int("batch_size", batch_size)
    return _pair_batches(_FlatEpisodes(episodes, config, normalizer), k, batch_size)


def _pair_batches(data: _FlatEpisodes, k: int, batch_size: int) -> Iterator[Batch]:
    episode_all, t_all = data.pairs(k)
    for start in range(0, len(episode_all), batch_size):
        episode, t = episode_all[start : start + batch_size], t_all[start : start + batch_size]
        position = data.positions(episode, t)
        keep = torch.full_like(t, k)
        actions, valid = data.chunk(position, keep)
        yield {
            "episode": episode,
            "t": t,
            "current": data.frames(position),
            "actions": actions,
            "valid": valid,
            "future": data.frames(position + k),
            "horizon": keep,
            **data.text_batch(episode),
        }
