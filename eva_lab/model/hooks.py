"""Named activations: read any block output without editing model code.

Every module of ω-EVA places a :class:`HookPoint` (an identity) at each quantity worth
inspecting; the hook point's qualified module name is the activation's name. With the modules
gathered under :class:`eva_lab.model.eva.Eva` the naming scheme is::

    world_model.blocks.{l}.out.{current|action|future}   branch outputs of block l (paper Sec. 3.3);
                                                         the last block has the future output only
    world_model.blocks.{l}.attn_weights                  (B, heads, T_q, T_k) attention probabilities
    world_model.current_out / world_model.future_out     c_t = C^{L-1} and I_f_hat = P_f(Q^L)
    policy.blocks.{l}.out                                action-query tokens after block l (Sec. 3.4)
    policy.blocks.{l}.{self_attn|vision_attn|text_attn}.attn_weights
    refiner.blocks.{l}.out.{current|future|proposal}     tri-branch outputs (Sec. 3.5); the last
                                                         block has the proposal output only
    refiner.blocks.{l}.attn_weights

Attention probabilities are only materialised while something listens to an
``attn_weights`` hook point; otherwise the fused ``scaled_dot_product_attention`` kernel runs.
So they are recorded only when asked for: by a name or pattern ending in ``attn_weights``, or
with ``attention=True``.
A module used on its own (a bare ``WorldModel``) has the same names without the prefix.

Hook points can also write (:func:`patching`, :func:`run_with_patches`): an activation is
replaced by a given tensor, by the tensors another run recorded (one per call, as
:func:`capture` lists them), or by a function of the activation, so a probe can move
information from one decision into another (activation patching) or along a direction
(steering) without editing model code.
"""

from __future__ import annotations

import fnmatch
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager

import torch
from torch import nn


class HookPoint(nn.Identity):
    """An identity whose qualified name is the name of the activation passing through it."""

    @property
    def active(self) -> bool:
        return len(self._forward_hooks) > 0


def hook_point_names(model: nn.Module) -> list[str]:
    """All activation names available in ``model``, in module order."""
    return [name for name, module in model.named_modules() if isinstance(module, HookPoint)]


def _is_attention(name: str) -> bool:
    return name.endswith("attn_weights")


def _name_patterns(names: Sequence[str]) -> list[str]:
    """``names`` with block indices collapsed to ``*``: a short, valid list of glob patterns."""
    return list(dict.fromkeys(re.sub(r"(?<=\.)\d+(?=\.|$)", "*", name) for name in names))


def _select(model: nn.Module, names: Sequence[str] | None, attention: bool) -> dict[str, HookPoint]:
    points = {name: m for name, m in model.named_modules() if isinstance(m, HookPoint)}
    if names is None:
        return {n: m for n, m in points.items() if attention or not _is_attention(n)}
    chosen: dict[str, HookPoint] = {}
    for pattern in names:
        matched = [n for n in points if fnmatch.fnmatchcase(n, pattern)]
        if not matched:
            raise ValueError(f"no activation named {pattern!r}; available: {_name_patterns(list(points))}")
        wants_attention = attention or _is_attention(pattern)
        chosen.update({n: points[n] for n in matched if wants_attention or not _is_attention(n)})
    return chosen


@contextmanager
def capture(
    model: nn.Module, names: Sequence[str] | None = None, attention: bool = False
) -> Iterator[dict[str, list[torch.Tensor]]]:
    """Record activations by name while the ``with`` block runs; hooks are removed afterwards.

    ``names`` are exact names or glob patterns (``"world_model.blocks.*.out.current"``); ``None``
    records every block output. Attention weights are recorded when the name or pattern ends in
    ``attn_weights``, or for any match while ``attention=True``. Each name maps to the list of
    tensors seen, in call order (a flow policy block fires once per Euler step). A name or
    pattern that matches nothing raises ``ValueError`` listing what is available.
    """
    cache: dict[str, list[torch.Tensor]] = {}
    handles = []
    for name, point in _select(model, names, attention).items():

        def record(_module, _inputs, output, name=name):
            cache.setdefault(name, []).append(output.detach())

        handles.append(point.register_forward_hook(record))
    try:
        yield cache
    finally:
        for handle in handles:
            handle.remove()


def run_with_cache(
    model: nn.Module, fn: Callable[[], object], names: Sequence[str] | None = None, attention: bool = False
) -> tuple[object, dict[str, list[torch.Tensor]]]:
    """Call ``fn()`` and return its result with the activations recorded by :func:`capture`."""
    with capture(model, names, attention) as cache:
        result = fn()
    return result, cache


Patch = torch.Tensor | Sequence[torch.Tensor] | Callable[[torch.Tensor], torch.Tensor]
"""What replaces an activation: one tensor (every call), a list (the k-th call gets the k-th, as
:func:`capture` records them) or a function of the activation."""


def _replacement(name: str, patch: Patch, output: torch.Tensor, call: int) -> torch.Tensor:
    if isinstance(patch, torch.Tensor):
        value = patch
    elif callable(patch):
        value = patch(output)
    else:
        if call >= len(patch):
            raise ValueError(f"patch for {name!r} holds {len(patch)} tensors; the hook point fired {call + 1} times")
        value = patch[call]
    if not isinstance(value, torch.Tensor) or value.shape != output.shape:
        got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
        raise ValueError(f"patch for {name!r} must have the activation's shape {tuple(output.shape)}, got {got}")
    return value.to(device=output.device, dtype=output.dtype)


@contextmanager
def patching(model: nn.Module, patches: Mapping[str, Patch]) -> Iterator[None]:
    """Replace activations by exact name while the ``with`` block runs; hooks are removed afterwards.

    Each value of ``patches`` is a :data:`Patch`; the replacement must have the activation's
    shape. A name that is not a hook point raises ``ValueError`` listing what is available.
    Patching an ``attn_weights`` point makes its module attend with the patched probabilities,
    through the explicit softmax (as while recording it), not the fused kernel.
    """
    points = {name: m for name, m in model.named_modules() if isinstance(m, HookPoint)}
    unknown = [name for name in patches if name not in points]
    if unknown:
        raise ValueError(f"no activation named {unknown[0]!r}; available: {_name_patterns(list(points))}")
    handles = []
    for name, patch in patches.items():
        calls = [0]

        def replace(_module, _inputs, output, name=name, patch=patch, calls=calls):
            calls[0] += 1
            return _replacement(name, patch, output, calls[0] - 1)

        handles.append(points[name].register_forward_hook(replace))
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


def run_with_patches(model: nn.Module, fn: Callable[[], object], patches: Mapping[str, Patch]) -> object:
    """Call ``fn()`` with the activations named in ``patches`` replaced (:func:`patching`)."""
    with patching(model, patches):
        return fn()
