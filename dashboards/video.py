"""Episode videos: the one frame composer and mp4 writer of eval, the recorder and the dashboard.

An episode is filmed as one frame per filmed step t (every step, or every N-th and the last: ``eva-
lab eval --video-every``). Each view is a row of four panels: the camera image o_t; the patch-norm
map (``probes.patch_norm``, paper Sec. 4.3) of the features of the frame the chunk in force was
decided on, over that frame; the decoded imagination of that chunk's t+H consequence (``decoders``,
the diagnostic decoder; paper Sec. 3.4); and the real frame H steps after the decision, once the
episode reached it. A text strip under the rows names the task, t, the chunk index, the refinement
size ||a_refined - a_proposal||_2 and the success so far.

Whatever films an episode first describes it as a :class:`Tape` (eval from its decision events,
:func:`tape_of_events`; the dashboard and the recorder from a session's episode,
:func:`tape_of_episode`), and :func:`film` turns a tape into frames, so every video is drawn by
one composer. :func:`write_video` writes them as H.264 (``avc1``: yuv420p, ``+faststart``, what
browsers play in a ``<video>`` tag) through PyAV's FFmpeg where it has an H.264 encoder, else with
OpenCV's ``VideoWriter`` (H.264 where that OpenCV can encode it, else MPEG-4 Part 2, ``mp4v``); the
result says which codec, and the MIME type a ``<video>``'s ``<source>`` announces it with.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from dashboards.futures import decode
from eva_lab.run import atomic_path, atomic_write_bytes
from eva_lab.validate import positive_int
from probes.patch_norm import heatmap_images

CODECS = ("avc1", "mp4v")
"""FourCC codes OpenCV tries in order: H.264, then MPEG-4 Part 2 (which every opencv-python-headless build has)."""

H264_ENCODERS = ("libx264", "libopenh264")
"""PyAV's FFmpeg encoders of H.264, tried in order (the PyPI wheels bundle libx264)."""

H264_PRESET = "veryfast"
"""libx264's speed preset: an episode film (81 frames of 512 x 288) encodes in 0.46 s against 1.24 s with the
default ``medium``, in a file of the same size and within 0.6 grey levels of its error (2-core AMD EPYC)."""

MP4V_MIME = 'video/mp4; codecs="mp4v.20.8"'
"""The MIME type of OpenCV's ``mp4v`` (FFmpeg's MPEG-4 Part 2 encoder: Simple Profile, level 0)."""

FPS = 20
"""Frames per second of a written video (one frame per observed step)."""

COLUMNS = ("o_t", "patch norm at decision", "imagined t+H", "real t+H")
"""What the four panels of a view's row show."""

_BLANK = (40, 40, 40)
_TEXT = (235, 235, 235)


@dataclass(frozen=True)
class Shot:
    """One decision of a tape: made at step ``t`` (chunk ``index``) from ``features`` ``(N, d_v)``.

    ``imagined`` is the imagination of the chunk's t+H consequence ``(N, d_v)`` (None: not imagined,
    e.g. a Stage 2 proposal), ``refinement`` its refinement size (None: no refiner ran).
    """

    t: int
    index: int
    features: torch.Tensor | None
    imagined: torch.Tensor | None
    refinement: float | None


@dataclass
class Tape:
    """An episode to film: ``frames[t]`` the images ``{view: uint8 (R, R, 3)}`` of each filmed step t, in order, and
    ``success[t]`` whether the task was solved at or before it."""

    task: str
    views: tuple[str, ...]
    horizon: int
    frames: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    success: dict[int, bool] = field(default_factory=dict)
    shots: list[Shot] = field(default_factory=list)

    def add(self, t: int, images: dict[str, np.ndarray], success: bool) -> None:
        """Step ``t``'s frame (after the last one added), ``success`` the step's own."""
        self.success[t] = bool(success) or any(self.success.values())
        self.frames[t] = images

    def shot_at(self, t: int) -> Shot | None:
        """The decision in force at step ``t`` (the last one made at or before it)."""
        made = [shot for shot in self.shots if shot.t <= t]
        return made[-1] if made else None


@dataclass(frozen=True)
class VideoFile:
    """A written video: ``frames`` frames of ``width`` x ``height`` pixels at ``fps``, encoded with ``codec``."""

    path: Path
    frames: int
    width: int
    height: int
    codec: str
    fps: int = FPS
    mime: str = "video/mp4"

    def to_dict(self) -> dict[str, Any]:
        return {
            "file": self.path.name,
            "frames": self.frames,
            "width": self.width,
            "height": self.height,
            "codec": self.codec,
            "mime": self.mime,
            "fps": self.fps,
        }


# -- tapes ---------------------------------------------------------------------------------------
def _shot(index: int, t: int, decision: Any) -> Shot:
    """A decision of the loop (``eva_lab.agent.AgentDecision``, or a stand-in without features) as a shot."""
    model = getattr(decision, "decision", None)
    future = getattr(model, "proposal_future", None)
    return Shot(
        t=t,
        index=index,
        features=getattr(decision, "features", None),
        imagined=None if future is None else future[0].detach().cpu(),
        refinement=getattr(decision, "refinement_size", None),
    )


def tape_of_events(task: str, views: tuple[str, ...], horizon: int, events: Sequence[Any], every: int = 1) -> Tape:
    """The tape of one episode from its decision events (``eva_lab.loop.DecisionEvent``), one frame every ``every``
    steps (the loop rendered step t where t % every == 0, ``render_frames=every``) and the last."""
    every = positive_int("every", every)
    tape = Tape(task, tuple(views), horizon)
    for event in events:
        if not tape.frames:
            tape.add(event.t, event.observation.images, False)
        tape.shots.append(_shot(event.index, event.t, event.decision))
        for t, frame in enumerate(event.frames, start=event.t + 1):
            last = event is events[-1] and t == event.t + len(event.frames)
            if t % every and not last:
                continue
            if frame.observation is None:
                raise ValueError(f"a filmed episode needs step {t} rendered (run it with render_frames={every})")
            tape.add(t, frame.observation.images, frame.success)
    return tape


def tape_of_episode(episode: Any, views: tuple[str, ...], horizon: int) -> Tape:
    """The tape of a dashboard session's episode (``dashboards.session.Episode``; its frames rendered)."""
    tape = Tape(episode.task, tuple(views), horizon)
    for frame in episode.frames:
        if frame.images is None:
            raise ValueError(f"step {frame.step} of {episode.name} has no images; seek to it to render it first")
        tape.add(frame.step, frame.images, frame.success)
    for record in episode.decisions:
        tape.shots.append(
            Shot(record.step, record.index, record.features, record.proposal_future, record.refinement_size)
        )
    return tape


# -- composing -----------------------------------------------------------------------------------
def fit(image: np.ndarray, size: int) -> np.ndarray:
    """``image`` resized to ``size`` x ``size`` (area averaging down, bilinear up)."""
    if image.shape[0] == size and image.shape[1] == size:
        return image
    shrink = size < image.shape[0]
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def blank(size: int, label: str) -> np.ndarray:
    """A dark panel saying why it is empty."""
    panel = np.full((size, size, 3), _BLANK, np.uint8)
    cv2.putText(panel, label, (4, size // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.3, _TEXT, 1, cv2.LINE_AA)
    return panel


def text_strip(lines: Sequence[str], width: int, line_height: int = 14) -> np.ndarray:
    """White lines of text on black, ``width`` pixels wide (the font shrunk until the longest line fits)."""
    strip = np.zeros((line_height * len(lines) + 4, width, 3), np.uint8)
    widest = max(cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 1.0, 1)[0][0] for line in lines)
    scale = min(0.38, (width - 8) / max(widest, 1))
    for i, line in enumerate(lines):
        y = line_height * (i + 1)
        cv2.putText(strip, line, (4, y), cv2.FONT_HERSHEY_SIMPLEX, scale, _TEXT, 1, cv2.LINE_AA)
    return strip


def _grid(tokens: torch.Tensor, views: int) -> int:
    """The patch grid g of ``(views * g * g, d)`` tokens."""
    grid = int(round((tokens.shape[0] / views) ** 0.5))
    if views * grid * grid != tokens.shape[0]:
        raise ValueError(f"{tokens.shape[0]} tokens are not {views} square patch grids")
    return grid


@dataclass
class Decoded:
    """Per shot: the patch-norm overlays and the decoded imagination (``{view: image}`` or None)."""

    overlay: dict[int, dict[str, np.ndarray] | None]
    imagined: dict[int, dict[str, np.ndarray] | None]


def overlays(tape: Tape) -> dict[int, dict[str, np.ndarray] | None]:
    """Per shot index: its patch-norm map over the frame it was decided on (``{view: image}``; None: no features)."""
    views, maps = tape.views, {}
    for shot in tape.shots:
        tokens = shot.features
        if tokens is None or shot.t not in tape.frames:
            maps[shot.index] = None
            continue
        maps[shot.index] = heatmap_images(tape.frames[shot.t], tokens, views, _grid(tokens, len(views)))
    return maps


def imaginations(tape: Tape, decoder) -> dict[int, dict[str, np.ndarray] | None]:
    """Per shot index: its decoded imagination (``{view: image}``; None: not imagined or no decoder), every
    imagination of the episode in one decoder batch."""
    futures = {s.index: s.imagined for s in tape.shots if s.imagined is not None}
    decoded = decode(decoder, futures, tape.views) if decoder is not None else {}
    return {shot.index: decoded.get(shot.index) for shot in tape.shots}


def _caption(tape: Tape, t: int, shot: Shot | None) -> list[str]:
    chunk = "-" if shot is None else str(shot.index)
    size = "-" if shot is None or shot.refinement is None else f"{shot.refinement:.3f}"
    solved = "yes" if tape.success[t] else "no"
    return [
        f"{tape.task}   t={t}   chunk {chunk}   refinement {size}   success so far: {solved}",
        " | ".join(COLUMNS) + f"  (H={tape.horizon})",
    ]


def compose(tape: Tape, t: int, decoded: Decoded, size: int, decoder_missing: str) -> np.ndarray:
    """The video frame of step ``t``: a row of :data:`COLUMNS` per view, then the text strip (uint8 RGB)."""
    shot = tape.shot_at(t)
    later_t = None if shot is None else shot.t + tape.horizon
    rows = []
    for view in tape.views:
        overlay = None if shot is None else decoded.overlay.get(shot.index)
        imagined = None if shot is None else decoded.imagined.get(shot.index)
        cells = [
            fit(tape.frames[t][view], size),
            fit(overlay[view], size) if overlay else blank(size, "no features"),
            fit(imagined[view], size) if imagined else blank(size, decoder_missing if shot else "no decision"),
            fit(tape.frames[later_t][view], size) if later_t in tape.frames else blank(size, "not reached"),
        ]
        rows.append(np.concatenate(cells, axis=1))
    body = np.concatenate(rows, axis=0)
    return np.concatenate([body, text_strip(_caption(tape, t, shot), body.shape[1])], axis=0)


def film(tape: Tape, decoder=None, size: int | None = None) -> list[np.ndarray]:
    """Every frame of ``tape`` composed (:func:`compose`); ``size`` is a panel's side (None: the frames' own)."""
    if not tape.frames:
        raise ValueError(f"the episode of {tape.task} has no frames to film")
    side = first_side(tape) if size is None else positive_int("size", size)
    return compose_all(tape, Decoded(overlays(tape), imaginations(tape, decoder)), side, missing_label(decoder))


def first_side(tape: Tape) -> int:
    """The side in pixels of the tape's first frame."""
    return next(iter(tape.frames.values()))[tape.views[0]].shape[0]


def missing_label(decoder) -> str:
    """What an imagination panel without an image says: no decoder, or a decision that imagined nothing."""
    return "no decoder" if decoder is None else "not imagined"


def compose_all(tape: Tape, decoded: Decoded, size: int, decoder_missing: str) -> list[np.ndarray]:
    """Every frame of ``tape`` (:func:`compose`), from its shots' overlays and imaginations ``decoded``."""
    return [compose(tape, t, decoded, size, decoder_missing) for t in tape.frames]


# -- writing -------------------------------------------------------------------------------------
def even(frame: np.ndarray) -> np.ndarray:
    """``frame`` with its last row and column repeated where its height or width is odd (yuv420p needs even)."""
    rows, cols = frame.shape[0] % 2, frame.shape[1] % 2
    return np.pad(frame, ((0, rows), (0, cols), (0, 0)), mode="edge") if rows or cols else frame


def write_video(path: Path, frames: Sequence[np.ndarray], fps: int = FPS) -> VideoFile:
    """Write RGB ``frames`` (uint8, one shape; an odd side padded to even) to the mp4 ``path`` atomically, as
    H.264 where an encoder of it is installed, else as the first codec OpenCV can write."""
    path = Path(path)
    if path.suffix != ".mp4":
        raise ValueError(f"a video must be written to a .mp4 file, got {str(path)!r}")
    if not frames:
        raise ValueError(f"no frames to write to {path}")
    for frame in frames:
        if frame.shape != frames[0].shape:
            raise ValueError(f"video frames must share one shape, got {frame.shape} and {frames[0].shape}")
    frames = [even(frame) for frame in frames]
    height, width = frames[0].shape[:2]
    encoder = _h264_encoder()
    with atomic_path(path) as tmp:
        if encoder is not None:
            codec, mime = "avc1", _write_h264(tmp, frames, fps, encoder)
        else:
            codec, mime = _write_opencv(tmp, frames, fps)
    return VideoFile(path, len(frames), width, height, codec, fps, mime)


def _write_h264(path: Path, frames: Sequence[np.ndarray], fps: int, encoder: str) -> str:
    """Encode ``frames`` as H.264 yuv420p into the mp4 ``path`` (moov first); returns the stream's MIME type."""
    import av

    with av.open(str(path), "w", format="mp4", options={"movflags": "+faststart"}) as container:
        stream = container.add_stream(encoder, rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        if encoder == "libx264":
            stream.options = {"preset": H264_PRESET}
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode(None))
        header = bytes(stream.codec_context.extradata or b"")
    return h264_mime(header)


def h264_mime(header: bytes) -> str:
    """The RFC 6381 MIME type ``video/mp4; codecs="avc1.PPCCLL"`` of an H.264 stream from its header (an
    ``avcC`` record or Annex B NAL units): profile, constraint flags and level of its sequence parameter set."""
    if header[:1] == b"\x01" and len(header) >= 4:  # avcC: version 1, then profile, constraints, level
        return f'video/mp4; codecs="avc1.{header[1:4].hex().upper()}"'
    at = header.find(b"\x00\x00\x01")
    while at >= 0:
        nal = header[at + 3 : at + 7]
        if len(nal) == 4 and nal[0] & 0x1F == 7:  # a sequence parameter set
            return f'video/mp4; codecs="avc1.{nal[1:4].hex().upper()}"'
        at = header.find(b"\x00\x00\x01", at + 3)
    return "video/mp4"


def _write_opencv(path: Path, frames: Sequence[np.ndarray], fps: int) -> tuple[str, str]:
    """Encode ``frames`` into ``path`` with OpenCV's first usable codec; returns it and its MIME type."""
    height, width = frames[0].shape[:2]
    encoded = path.with_name(path.name + ".mp4")  # OpenCV's container follows the file name's extension
    try:
        codec, writer = _writer(encoded, width, height, fps)
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()
        os.replace(encoded, path)
    finally:
        encoded.unlink(missing_ok=True)
    return codec, MP4V_MIME if codec == "mp4v" else "video/mp4"


@cache
def _h264_encoder() -> str | None:
    """The first of :data:`H264_ENCODERS` that PyAV can open (None: PyAV is not installed or has none)."""
    try:
        import av
    except ImportError:
        return None
    for name in H264_ENCODERS:
        if name in av.codecs_available:
            try:
                av.CodecContext.create(name, "w")
            except (av.FFmpegError, ValueError):
                continue
            return name
    return None


def _open(path: Path, codec: str, width: int, height: int, fps: int) -> cv2.VideoWriter | None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, (width, height))
    return writer if writer.isOpened() else None


def _writer(path: Path, width: int, height: int, fps: int) -> tuple[str, cv2.VideoWriter]:
    for codec in _codecs():
        writer = _open(path, codec, width, height, fps)
        if writer is not None:
            return codec, writer
    raise ValueError(f"OpenCV {cv2.__version__} cannot open an mp4 writer with any of {CODECS} for {path}")


@cache
def _codecs() -> tuple[str, ...]:
    """:data:`CODECS` that open a writer on this machine (tried once per process, the failures kept off stderr)."""
    import tempfile

    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # read when FFmpeg first opens a writer
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        with tempfile.TemporaryDirectory() as folder:
            usable = []
            for codec in CODECS:
                writer = _open(Path(folder) / f"probe-{codec}.mp4", codec, 16, 16, FPS)
                if writer is not None:
                    writer.release()
                    usable.append(codec)
    finally:
        cv2.utils.logging.setLogLevel(level)
    return tuple(usable)


def write_poster(path: Path, frame: np.ndarray) -> Path:
    """One RGB frame as the PNG ``path`` (a video's poster), written atomically."""
    ok, data = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"OpenCV could not encode a {frame.shape} frame as PNG for {path}")
    atomic_write_bytes(Path(path), data.tobytes())
    return Path(path)


def read_video(path: Path) -> list[np.ndarray]:
    """Every frame of a video as uint8 RGB (OpenCV's ``VideoCapture``)."""
    capture = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                return frames
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    finally:
        capture.release()


def write_episode(episode: Any, path: Path, views: tuple[str, ...], horizon: int, decoder=None, size=None) -> VideoFile:
    """A dashboard session's episode (``dashboards.session.Episode``) filmed to the mp4 ``path``."""
    return write_video(path, film(tape_of_episode(episode, views, horizon), decoder, size))
