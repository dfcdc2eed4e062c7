"""Parameter counts of the ω-EVA modules and the ``eva-lab info`` command (paper Sec. 4.1).

The paper counts "approximately 0.8B" parameters for the Stage 2 world-model--policy stack and
"approximately 1.2B" with the Stage 3 refiner; "both counts include the frozen DINOv3 visual
encoder but exclude the frozen T5 text encoder". :func:`parameter_breakdown` counts the same
way: ``stage2_total = vision_encoder + world_model + policy`` and ``stage3_total = stage2_total +
refiner``. Every module is built on the ``meta`` device, so no memory is allocated, no weights
are read and even the paper preset is counted in moments.

The vision encoder is the architecture :mod:`eva_lab.encoders.vision` would run: DINOv3
ViT-S/16 for ``dinov3`` and ``dinov3-random`` (hidden 384, 12 layers, 6 heads, MLP 1536,
patch 16, 4 register tokens: ``facebook/dinov3-vits16-pretrain-lvd1689m``), and for
``efficientnet-lite0`` the stem and MBConv blocks up to stride 16 (the 112-channel map used as
patch tokens; the stride-32 blocks, head convolution and classifier never run and are not
counted).
"""

from __future__ import annotations

import json as jsonlib
from typing import Any

import torch
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.config import preset as build_preset
from eva_lab.model.policy import FlowPolicy
from eva_lab.model.refiner import Refiner
from eva_lab.model.world_model import WorldModel

MODULES: tuple[str, ...] = ("vision_encoder", "world_model", "policy", "refiner")
COUNTING = "frozen vision encoder included, text encoder excluded (paper Sec. 4.1)"


def _vision_encoder(config: EvaConfig) -> nn.Module:
    """The frozen vision encoder's architecture (call under ``torch.device('meta')``)."""
    from eva_lab.encoders import vision

    name = config.vision.encoder
    if name in ("dinov3", "dinov3-random"):
        encoder = vision.build_dinov3_random()
    elif name == "efficientnet-lite0":
        from efficientnet_lite_pytorch import EfficientNet

        encoder = vision.EfficientNetLiteEncoder(name, EfficientNet.from_name("efficientnet-lite0", image_size=None))
    else:
        raise ValueError(
            f"vision.encoder={name!r} has no parameter count here; "
            "expected one of ['dinov3', 'dinov3-random', 'efficientnet-lite0']"
        )
    if encoder.feature_dim != config.vision.feature_dim:
        raise ValueError(
            f"vision.feature_dim={config.vision.feature_dim} but the {name} encoder emits "
            f"{encoder.feature_dim}-dimensional tokens"
        )
    return encoder


def build_meta_modules(config: EvaConfig) -> dict[str, nn.Module]:
    """The four modules of ``config`` on the ``meta`` device, keyed as in :data:`MODULES`."""
    with torch.device("meta"):
        return {
            "vision_encoder": _vision_encoder(config),
            "world_model": WorldModel(config),
            "policy": FlowPolicy(config),
            "refiner": Refiner(config),
        }


def _count(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def _parts(module: nn.Module) -> dict[str, int]:
    """Parameters per direct parameter and child; a ``ModuleDict`` child is split by key."""
    parts = {name: p.numel() for name, p in module.named_parameters(recurse=False)}
    for name, child in module.named_children():
        items = child.items() if isinstance(child, nn.ModuleDict) else [(None, child)]
        for key, sub in items:
            count = _count(sub)
            if count:
                parts[name if key is None else f"{name}.{key}"] = count
    return parts


def _module_report(module: nn.Module) -> dict[str, Any]:
    report: dict[str, Any] = {
        "total": _count(module),
        "trainable": _count(module, trainable_only=True),
        "parts": _parts(module),
    }
    blocks = getattr(module, "blocks", None)
    if isinstance(blocks, nn.ModuleList):
        report["blocks"] = [{"total": _count(block), "parts": _parts(block)} for block in blocks]
    return report


def parameter_report(config: EvaConfig) -> dict[str, Any]:
    """Totals, trainable counts and per-part / per-block breakdowns of every module.

    ``params`` is :func:`parameter_breakdown`. ``trainable`` gives each module's trainable
    count (0 for the frozen encoder) and what each stage optimises by default (Alg. 1):
    Stage 1 W, Stage 2 W and pi (co-trained with lambda_wm), Stage 3 R alone.
    """
    modules = build_meta_modules(config)
    counts = {name: _count(module) for name, module in modules.items()}
    stage2 = counts["vision_encoder"] + counts["world_model"] + counts["policy"]
    trainable = {name: _count(module, trainable_only=True) for name, module in modules.items()}
    reports = {name: _module_report(module) for name, module in modules.items()}
    reports["vision_encoder"]["name"] = config.vision.encoder
    return {
        "params": {**counts, "stage2_total": stage2, "stage3_total": stage2 + counts["refiner"]},
        "trainable": {
            **trainable,
            "stage1": trainable["world_model"],
            "stage2": trainable["world_model"] + trainable["policy"],
            "stage3": trainable["refiner"],
        },
        "modules": reports,
        "counting": COUNTING,
    }


def parameter_breakdown(config: EvaConfig) -> dict[str, int]:
    """``{vision_encoder, world_model, policy, refiner, stage2_total, stage3_total}`` parameter counts."""
    return parameter_report(config)["params"]


def _human(count: int) -> str:
    for unit, size in (("B", 1e9), ("M", 1e6), ("K", 1e3)):
        if count >= size:
            return f"{count / size:.2f}{unit}"
    return str(count)


def _print_tables(config: EvaConfig, report: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    settings = Table(title=f"eva-lab preset {config.name!r}", show_header=True)
    settings.add_column("section")
    settings.add_column("settings")
    for section, values in config.to_dict().items():
        if isinstance(values, dict):
            settings.add_row(section, ", ".join(f"{k}={v}" for k, v in values.items()))
    console.print(settings)

    params, trainable, modules = report["params"], report["trainable"], report["modules"]
    table = Table(title="parameters", caption=report["counting"])
    for column in ("module", "parameters", "", "trainable", "detail"):
        table.add_column(column, justify="left" if column in ("module", "detail") else "right")
    for name in MODULES:
        blocks = modules[name].get("blocks")
        if name == "vision_encoder":
            detail = f"{config.vision.encoder}, frozen"
        else:
            detail = f"{len(blocks)} blocks: {_human(sum(b['total'] for b in blocks))}"
        table.add_row(name, f"{params[name]:,}", _human(params[name]), f"{trainable[name]:,}", detail)
    table.add_section()
    for name, detail in (("stage2_total", "encoder + W + pi"), ("stage3_total", "stage 2 + R")):
        table.add_row(name, f"{params[name]:,}", _human(params[name]), "", detail)
    console.print(table)


def info(preset: str = "small", json: bool = False) -> int:
    """Print a preset's configuration and its parameter counts, counted as in paper Sec. 4.1.

    Args:
        preset: Preset name: tiny, small or paper.
        json: Print one JSON object (preset, config, params, trainable, modules) instead of tables.
    """
    config = build_preset(preset)
    report = parameter_report(config)
    if json:
        print(jsonlib.dumps({"preset": preset, "config": config.to_dict(), **report}, indent=2))
    else:
        _print_tables(config, report)
    return 0
