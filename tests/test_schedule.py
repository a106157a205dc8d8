"""The suite's tooling: its file order (tests/schedule.py: the slowest files first, a file's tests together), the
record of each file's seconds, and tools/suite_profile.py's sums and schedules."""

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

import schedule


def test_the_slowest_files_go_first_a_new_file_before_them_and_a_files_tests_stay_together_in_their_order():
    nodeids = ("test_a.py::one", "test_a.py::two", "test_b.py::one", "test_c.py::one", "test_c.py::two",
               "test_new.py::one", "test_d.py::one")
    items = [SimpleNamespace(path=Path("tests") / n.split("::")[0], nodeid=n) for n in nodeids]
    schedule.slowest_files_first(items, {"test_a.py": 5.0, "test_c.py": 300.0, "test_d.py": 40.0, "test_b.py": 0.5})
    assert [i.nodeid for i in items] == ["test_new.py::one", "test_c.py::one", "test_c.py::two", "test_d.py::one",
                                         "test_a.py::one", "test_a.py::two", "test_b.py::one"]


def test_this_sessions_files_run_in_the_recorded_order(request):
    seconds = schedule.read_seconds()
    files = list(dict.fromkeys(item.path.name for item in request.session.items))
    order = [seconds.get(name, float("inf")) for name in files]
    assert order == sorted(order, reverse=True), list(zip(files, order))


def test_a_record_is_written_slowest_first_and_read_back(tmp_path):
    path = tmp_path / "file_seconds.json"
    path.write_text('{"test_gone.py": 99.0}')
    schedule.record({"test_a.py": 10.04, "test_b.py": 30.0, "test_c.py": 1.0}, path)
    assert list(json.loads(path.read_text()).items()) == [("test_b.py", 30.0), ("test_a.py", 10.0), ("test_c.py", 1.0)]
    assert schedule.read_seconds(path) == {"test_b.py": 30.0, "test_a.py": 10.0, "test_c.py": 1.0}
    assert schedule.read_seconds(tmp_path / "absent.json") == {}


def test_the_record_names_only_test_files_that_exist():
    # a renamed or removed file would linger in the record that tools/suite_profile.py reports, without a word
    recorded = schedule.read_seconds()
    assert recorded, "tests/file_seconds.json is missing or empty"
    assert all((schedule.SECONDS_FILE.parent / name).is_file() for name in recorded), sorted(recorded)


def test_the_suite_profile_sums_each_files_compiling_and_names_programs_two_files_compile(tmp_path, capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
    import suite_profile

    log = tmp_path / "compiles.tsv"
    log.write_text("\n".join([
        "tests/test_a.py::one\tstep\tjaxpr_trace_duration\t1.5",
        "tests/test_a.py::one\tstep\tjaxpr_to_mlir_module_duration\t0.5",
        "tests/test_a.py::one\tstep\tbackend_compile_duration\t4.0",
        "tests/test_a.py::two\tloss\tbackend_compile_duration\t2.0",
        "tests/test_b.py::one\tstep\tbackend_compile_duration\t3.0",
        "tests/test_b.py::one\t\tcache_hits\t0.0"]) + "\n")
    rows = suite_profile.read_log(log)
    files = suite_profile.per_file(rows)
    assert files["test_a.py"]["compiling"] == 8.0 and files["test_a.py"]["XLA"] == 6.0
    assert files["test_a.py"]["compiles"] == 2 and files["test_b.py"]["cache_hits"] == 1
    assert suite_profile.shared_programs(rows) == [("step", 2, 2, 7.0)]  # "loss" is test_a.py's alone
    seconds = tmp_path / "file_seconds.json"
    schedule.record({"test_a.py": 20.0, "test_b.py": 5.0}, seconds)
    assert suite_profile.main([str(log), "--seconds", str(seconds), "--workers", "0"]) == 0
    assert "| test_a.py | 20.0 | 8 | 2 | 0 | 6 | 2 | 0 | 12 |" in capsys.readouterr().out  # 12 s computing

    log.write_text("tests/test_a.py::one\tstep\t4.0\n")
    with pytest.raises(SystemExit, match=r"compiles.tsv:1: expected 4 tab-separated fields"):
        suite_profile.read_log(log)
    log.write_text("tests/test_a.py::one\tstep\tbackend_compile_duration\tfour\n")
    with pytest.raises(SystemExit, match=r"compiles.tsv:1: the seconds field is 'four', not a number"):
        suite_profile.read_log(log)


def test_the_suite_profile_schedules_the_files_on_the_processes():
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
    import suite_profile

    seconds = {"test_many.py": 10.0, "test_one.py": 100.0, "test_two.py": 90.0, "test_x.py": 20.0}
    counts = {"test_many.py": 60, "test_one.py": 1, "test_two.py": 2, "test_x.py": 3}
    orders = suite_profile.orders(counts, seconds)
    assert orders["by test count"] == ["test_many.py", "test_x.py", "test_two.py", "test_one.py"]
    assert orders["slowest first"] == ["test_one.py", "test_two.py", "test_x.py", "test_many.py"]
    # by count: many (10) and x (20) start, two joins the first at 10 (100), one the second at 20 (120)
    assert suite_profile.makespan(orders["by test count"], seconds) == 120.0
    assert suite_profile.makespan(orders["slowest first"], seconds) == 110.0  # one | two, x at 90, many at 100
