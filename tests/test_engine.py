"""The study engine on fakes: dependencies when marking, restarts, the record after every unit, the executor choice."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest

from eva_lab.run import RunDir
from probes import engine


@dataclass(frozen=True)
class Unit:
    id: str
    kind: str = "train"
    after: tuple[str, ...] = ()
    estimate_s: float = 1.0
    done: bool = False
    note: str = ""


UNITS = [Unit("a"), Unit("b", after=("a",)), Unit("c"), Unit("d", "eval", after=("b", "c"))]


class Log(engine.StudyLog):
    def __init__(self, run: RunDir, units: list[Unit], written: list[list[str]]):
        super().__init__(run, "study")
        self.units = {u.id: {"status": "skipped" if u.done else "pending", "wall_s": 0.0} for u in units}
        self.written = written

    def content(self, complete: bool) -> dict:
        self.written.append(sorted(uid for uid, r in self.units.items() if r["status"] == "ran"))
        return {"units": self.units, "complete": complete}


def test_a_unit_waits_for_a_pending_unit_it_reads_and_a_held_one_says_why():
    on_disk = {"b", "c", "d"}
    marked, found = engine.mark(UNITS, lambda u: engine.Status(u.id in on_disk, "", {"id": u.id}))
    assert [(u.id, u.done, u.note) for u in marked] == [
        ("a", False, ""), ("b", False, "after a"), ("c", True, ""), ("d", False, "after b")
    ]  # fmt: skip
    assert found == {"c": {"id": "c"}}
    held, _ = engine.mark(UNITS, lambda u: engine.Status(False), lambda u: "not selected" if u.id == "d" else "")
    assert [u.note for u in held] == ["", "after a", "", "not selected"]


def test_in_process_units_run_in_order_restart_after_what_they_read_and_are_recorded_one_by_one(tmp_path):
    run = RunDir(tmp_path / "run")
    (run.root / "probes").mkdir(parents=True)
    units = [UNITS[0], UNITS[1], UNITS[2], Unit("d", "eval", after=("x",))]  # x: done before this call
    written: list[list[str]] = []
    log, calls = Log(run, units, written), []

    def call(unit: Unit, restart: bool) -> dict:
        calls.append((unit.id, restart))
        return {"by": unit.id}

    with engine.Progress(units, ("train", "eval"), False) as bar:
        order = engine.execute(units, call, log, bar)
    assert order == ["a", "b", "c", "d"]
    assert calls == [("a", False), ("b", True), ("c", False), ("d", False)]
    assert written == [["a"], ["a", "b"], ["a", "b", "c"], ["a", "b", "c", "d"]]
    record = json.loads(run.probe_result("study").read_text())
    assert record["units"]["b"] == {"status": "ran", "wall_s": pytest.approx(record["units"]["b"]["wall_s"]),
                                    "work_s": record["units"]["b"]["wall_s"], "result": {"by": "b"}}  # fmt: skip


def test_the_executor_is_in_process_unless_a_ray_address_is_given():
    assert isinstance(engine.executor(None), engine.InProcess)
    on_ray = engine.executor("auto", alone=("timing",))
    assert isinstance(on_ray, engine.OnRay) and on_ray.address == "auto" and on_ray.alone == ("timing",)
    with pytest.raises(ValueError, match="ray address"):
        engine.OnRay("")


def test_on_ray_a_unit_starts_once_what_it_reads_finished_and_an_alone_kind_runs_by_itself():
    on_ray = engine.OnRay(alone=("timing",))
    units = [*UNITS, Unit("t", "timing")]
    assert on_ray._ready(units[0], units, set(), [])
    assert not on_ray._ready(units[1], units, set(), [units[0]])  # reads a, in flight
    assert on_ray._ready(units[1], units, {"a"}, [units[2]])
    assert not on_ray._ready(units[4], units, {"a", "b", "c", "d"}, [units[2]])  # a timing waits for quiet
    assert not on_ray._ready(units[2], units, set(), [units[4]])  # nothing starts beside a timing
    assert on_ray._ready(Unit("e", after=("elsewhere",)), units, set(), [])  # done before this call


def test_on_ray_without_the_ray_extra_is_refused_before_anything_runs(monkeypatch):
    real = engine.importlib.util.find_spec
    monkeypatch.setattr(engine.importlib.util, "find_spec", lambda name: None if name == "ray" else real(name))
    with pytest.raises(ValueError, match=r"--ray auto needs the ray extra"):
        engine.executor("auto")


class FakeRay:
    """A Ray of ``cpus`` CPUs that runs each task when it is waited for, the oldest first, and records how many
    were in flight at each submission."""

    class exceptions:  # noqa: N801 (ray.exceptions)
        class RayTaskError(Exception):
            pass

    def __init__(self, cpus: float):
        self.cpus, self.queue, self.in_flight = cpus, [], []

    def is_initialized(self) -> bool:
        return True

    def cluster_resources(self) -> dict:
        return {"CPU": self.cpus}

    def remote(self, **options):
        fake = self

        class Task:
            @staticmethod
            def remote(call, unit, restart, threads):
                fake.queue.append((call, unit, restart, threads))
                fake.in_flight.append(len(fake.queue))
                return fake.queue[-1]

        return lambda function: Task

    def wait(self, refs, num_returns):
        return (refs[0],), refs[1:]

    def get(self, ref):
        self.queue.remove(ref)
        call, unit, restart, _ = ref
        return 0.0, call(unit, restart)

    def cancel(self, ref):
        pass


def test_on_ray_starts_no_more_units_than_the_cluster_has_cpus_and_each_when_it_starts(monkeypatch):
    import sys

    fake, on_ray, on_two = FakeRay(cpus=2), engine.OnRay("local"), engine.OnRay("local", cpus=2)
    monkeypatch.setitem(sys.modules, "ray", fake)
    units = [Unit(f"u{i}") for i in range(5)]
    started, finished = [], []

    def on_start(unit):
        started.append((unit.id, len(fake.queue)))
        return False

    on_ray.run(units, lambda unit, restart: unit.id, on_start, lambda u, s, r: finished.append(r))
    assert finished == [u.id for u in units] and max(fake.in_flight) == 2
    assert [queued for _, queued in started] == [0, 1, 1, 1, 1]  # started only beside at most one other
    assert on_two.slots(fake) == 1 and on_ray.slots(FakeRay(0.5)) == 1
