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

``future_pairs`` serves evaluation: for a fixed K it yields every (o_t, chunk truncated to K,
o_{t+K}), so an imagination is always compared with the observation after executing the same
number of actions (docs/architecture.md, "Horizon of an imagination").

All tensors are gathered from flat, precomputed arrays with torch indexing; there is no Python
loop over the batch.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch

from eva_lab.config import ActionKind, EvaConfig
from eva_lab.data.episodes import Episode
from eva_lab.data.normalize import ActionNormalizer
from eva_lab.validate import is_int, positive_int

Batch = dict[str, torch.Tensor]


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
        pick = torch.randint(len(self), (batch_size,), generator=self.generator)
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


def make_sampler(
    stage: int, episodes: Sequence[Episode], config: EvaConfig, normalizer: ActionNormalizer, seed: int
) -> Sampler:
    """The sampler for training ``stage`` (1, 2 or 3), seeded for reproducible batches."""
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
