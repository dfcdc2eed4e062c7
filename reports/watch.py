"""The report's "Watch" section: the filmed episodes of each evaluation, failures first.

``eva-lab eval --videos N`` films the first N episodes of every task (``eva_lab.eval.videos``)
and lists them in ``eval/videos/<result>/videos.json``. For every result with such a list, the
section shows per task its failed episodes, then its successful ones, each as an HTML5 video in
report.html and as its poster frame (the episode's last frame) linked to the video in report.md.
The videos stay beside the report in the run (never embedded): every path is rebuilt from the
listed task and episode by ``RunDir`` and must resolve inside the run's ``eval/``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eva_lab.run import RunDir, read_json
from reports.blocks import Heading, Paragraph, Report, VideoBlock
from reports.inputs import ReportInputError, _eval_results, _inside, reading

CODEC_NOTE = {
    "avc1": "H.264",
    "mp4v": "MPEG-4 Part 2 (neither PyAV nor OpenCV had an H.264 encoder; browsers do not play it, VLC or mpv do)",
}
"""How each codec a video can be written with (``dashboards.video.write_video``) is named in the section."""

MIME = {"avc1": "video/mp4", "mp4v": 'video/mp4; codecs="mp4v.20.8"'}
"""The MIME type of a listed video that does not record its own (written before videos recorded it)."""


def mime(entry: dict[str, Any]) -> str:
    """The MIME type a listed video's ``<source>`` announces: its recorded one, else its codec's."""
    return str(entry.get("mime") or MIME.get(entry.get("codec", ""), "video/mp4"))


def _command(run: RunDir, result: dict[str, Any]) -> str:
    settings = result["settings"]
    return f"eva-lab eval --run {run.root} --checkpoint {settings['checkpoint']} --mode {settings['mode']} --videos 2"


def filmed(run: RunDir, result_path: Path, result: dict[str, Any]) -> list[dict[str, Any]]:
    """The listed episodes of one result whose video is on disk, each with its ``video`` and ``poster`` paths."""
    index = run.eval_video_index(result_path.name)
    if not index.is_file():
        return []
    command = _command(run, result)
    with reading([index], "list of episode videos", command):
        data = read_json(_inside(run, index, run.eval), "list of episode videos")
        entries = []
        for entry in data["episodes"]:
            video = _inside(run, run.eval_video(result_path.name, entry["task"], int(entry["episode"])), run.eval)
            poster = _inside(run, video.with_suffix(".png"), run.eval)
            if video.is_file() and poster.is_file():
                entries.append({**entry, "video": video, "poster": poster, "success": bool(entry["success"])})
    if data.get("settings") != result["settings"]:
        raise ReportInputError(f"{index} lists the videos of other settings than {result_path}; rerun `{command}`")
    return entries


def watch_blocks(result_path: Path, entries: list[dict[str, Any]]) -> list[Heading | Paragraph | VideoBlock]:
    """Per task (in the listed order), the failed episodes first, then the successful ones."""
    blocks: list[Heading | Paragraph | VideoBlock] = [Heading(f"Watch: {result_path.stem}", level=3)]
    codecs = sorted({e["codec"] for e in entries})
    blocks.append(
        Paragraph(
            f"{len(entries)} filmed episode(s) of {result_path.name}; per row and view: o_t, the patch-norm map at "
            "the decision, the decoded imagination of the chunk's t+H consequence, the real frame at t+H. Codec: "
            + "; ".join(CODEC_NOTE.get(c, c) for c in codecs)
            + "."
        )
    )
    for task in dict.fromkeys(e["task"] for e in entries):
        ordered = sorted((e for e in entries if e["task"] == task), key=lambda e: (e["success"], e["episode"]))
        for e in ordered:
            outcome = "success" if e["success"] else "failure"
            matched = "" if e.get("matches_result", True) else " (replayed with another outcome than the result's)"
            caption = f"{task} episode {e['episode']} (seed {e['seed']}): {outcome} after {e['steps']} steps{matched}"
            blocks.append(VideoBlock(e["video"], e["poster"], caption, mime(e)))
    return blocks


def watch_section(report: Report) -> None:
    """The Watch section: every evaluation's filmed episodes; a note on how to film them when there are none."""
    run = report.run
    report.add(Heading("Watch"))
    shown = False
    for path, result in _eval_results(run):
        entries = filmed(run, path, result)
        if entries:
            report.add(*watch_blocks(path, entries))
            shown = True
    if not shown:
        report.add(Paragraph(f"No filmed episodes: `eva-lab eval --run {run.root} --videos 2` films two per task."))
