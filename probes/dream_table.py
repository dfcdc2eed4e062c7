"""The chained-imagination probe's table and its reading, from ``probes/dream.json``.

:func:`dream_rows` is one row per source and chain length r (intervals: bootstrap over episodes);
:func:`dream_reading` says, per source, where the longest chain's latent L1 stands against
copy-current and up to which r it stays below. The command (:func:`probes.dream.command`) prints
them; the report's section (:mod:`reports.dream`) shows them.
"""

from __future__ import annotations

from typing import Any

from eva_lab.stats.formatting import interval_text
from probes.dream_chain import SOURCE_LABELS, SOURCES

HEADERS = [
    "trajectories",
    "r (steps ahead)",
    "n episodes / chains",
    "L1: imagination",
    "L1: copy-current",
    "L1 difference [95%]",
    "cosine: imagination / copy",
    "SSIM: imagination",
    "SSIM: copy-current",
    "SSIM: ceiling",
    "SSIM difference [95%]",
]


def dream_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """The table: one row per source and r (intervals: bootstrap over episodes)."""
    rows = [
        [
            SOURCE_LABELS[row["source"]],
            f"{row['r']} ({row['steps_ahead']})",
            f"{row['episodes']} / {row['chains']}",
            interval_text(row["latent_l1"]["dream"], 4),
            interval_text(row["latent_l1"]["copy_current"], 4),
            interval_text(row["dream_minus_copy"]["latent_l1"], 4, sign=True),
            f"{row['latent_cosine']['dream']['mean']:.4f} / {row['latent_cosine']['copy_current']['mean']:.4f}",
            interval_text(row["ssim"]["dream"], 3),
            interval_text(row["ssim"]["copy_current"], 3),
            interval_text(row["ssim"]["ceiling"], 3),
            interval_text(row["dream_minus_copy"]["ssim"], 3, sign=True),
        ]
        for row in data["rows"]
    ]
    return HEADERS, rows


BELOW = "below copy-current"


def _verdict(difference: dict[str, float]) -> str:
    """Where the chained imagination's L1 stands against copy-current, by the paired interval over episodes
    (one episode has no interval to read, so no verdict)."""
    if difference["n"] < 2:
        return "no verdict without an interval at n = 1"
    if difference["high"] < 0:
        return f"{BELOW} at n = {difference['n']}"
    if difference["low"] > 0:
        return f"above copy-current at n = {difference['n']}"
    return f"not distinguishable at n = {difference['n']}"


def _source_reading(rows: list[dict[str, Any]]) -> str:
    last = rows[-1]
    head = (
        f"on {SOURCE_LABELS[last['source']]}, after r = {last['r']} chunks the chained imagination's latent L1 is "
        f"{last['latent_l1']['dream']['mean']:.4f} against {last['latent_l1']['copy_current']['mean']:.4f} for "
        f"copy-current ({_verdict(last['dream_minus_copy']['latent_l1'])} episodes)"
    )
    verdicts = [_verdict(row["dream_minus_copy"]["latent_l1"]) for row in rows]
    below = next((i for i, verdict in enumerate(verdicts) if not verdict.startswith(BELOW)), len(rows))
    if below == len(rows):
        return head + f"; it stays below copy-current at every r = 1..{last['r']}"
    if not below:
        return head + f"; already at r = {rows[0]['r']} it is {verdicts[0]}"
    up_to, then = rows[below - 1]["r"], rows[below]["r"]
    return head + f"; it stays below copy-current up to r = {up_to}; at r = {then} it is {verdicts[below]}"


def dream_reading(data: dict[str, Any]) -> str:
    """One or two sentences from the rows: per source, the L1 after the longest chain against copy-current,
    and up to which r it stays below (paired 95% intervals over episodes)."""
    parts = [
        _source_reading(rows) for rows in ([row for row in data["rows"] if row["source"] == s] for s in SOURCES) if rows
    ]
    if not parts:
        return "No trajectory had a chunk ahead of any start, so nothing was chained."
    text = "; ".join(parts)
    return text[0].upper() + text[1:] + "."
