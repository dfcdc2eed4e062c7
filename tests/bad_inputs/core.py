"""Bad inputs caught by the shared foundations: the run directory, names that become paths, devices."""

from __future__ import annotations

from eva_lab.run import RunDir
from eva_lab.validate import device, positive_int
from tests.bad_inputs import Case


def _file(paths):
    target = paths.tmp / "not-a-run"
    target.write_text("x")
    return target


CASES = [
    Case("run-is-a-file", names=("is a file",), call=lambda p: RunDir(_file(p))),
    Case(
        "checkpoint-name-escapes",
        names=("'../../x/stage3'",),
        call=lambda p: RunDir(p.run).checkpoint("../../x/stage3"),
    ),
    Case(
        "encoder-name-escapes", names=("'../../../x'",), call=lambda p: RunDir(p.run).vision_features("../../../x", 64)
    ),
    Case("probe-name-escapes", names=("'a/b'",), call=lambda p: RunDir(p.run).probe_result("a/b")),
    Case("device-bogus", names=("'bogus'", "torch device"), call=lambda p: device("--device", "bogus")),
    Case("count-is-bool", names=("True", "positive integer"), call=lambda p: positive_int("episodes", True)),
    Case("unknown-command", names=("'bogus'",), argv=lambda p: ["bogus"], one_line=True),
]
