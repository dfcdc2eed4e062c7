"""Bad inputs of ``eva-lab probe verify``: settings are refused before anything is read or run."""

from __future__ import annotations

from tests.bad_inputs import Case, Paths


def _settings(**options):
    from probes.verify import VerifySettings

    return VerifySettings(**options)


def _probe(paths: Paths, **options):
    from probes.verify import VerifySettings, run_probe

    return run_probe(paths.run, VerifySettings(**options), progress=False)


CASES = [
    Case("verify-without-imagined", names=("futures", "'imagined'"), call=lambda p: _settings(futures=("oracle",))),
    Case("verify-unknown-future", names=("future", "'perfect'"), call=lambda p: _settings(futures=("perfect",))),
    Case("verify-unknown-part", names=("part", "'everything'"), call=lambda p: _settings(parts=("everything",))),
    Case("verify-no-parts", names=("parts", "at least one"), call=lambda p: _settings(parts=())),
    Case("verify-frames-zero", names=("max_frames", "0"), call=lambda p: _settings(max_frames=0)),
    Case("verify-points-zero", names=("points", "0"), call=lambda p: _settings(points=0)),
    Case("verify-seed-negative", names=("seed", "-1"), call=lambda p: _settings(seed=-1)),
    Case(
        "verify-candidates-three",
        names=("candidates must be an integer >= 4", "got 3"),
        call=lambda p: _settings(candidates=3),
    ),
    Case(
        "verify-cli-candidates-three",
        names=("candidates must be an integer >= 4", "got 3"),
        argv=lambda p: ["probe", "verify", "--run", str(p.run), "--candidates", "3"],
    ),
    Case("verify-not-a-run", names=("does not exist",), call=lambda p: _probe(Paths(p.tmp, p.tmp / "nowhere"))),
    Case(
        "verify-cli-unknown-part",
        names=("part", "'everything'"),
        argv=lambda p: ["probe", "verify", "--run", str(p.run), "--parts", "everything"],
    ),
]
