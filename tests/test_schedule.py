"""The suite's file order (tests/schedule.py): the slowest files first, a file's tests together, the record kept."""

import json
from pathlib import Path
from types import SimpleNamespace

import schedule


def _items(*nodeids):
    return [SimpleNamespace(path=Path("tests") / n.split("::")[0], nodeid=n) for n in nodeids]


def test_the_slowest_files_go_first_and_a_files_tests_stay_together_in_their_order():
    items = _items("test_a.py::one", "test_a.py::two", "test_b.py::one", "test_c.py::one", "test_c.py::two",
                   "test_new.py::one", "test_d.py::one")
    schedule.slowest_files_first(items, {"test_a.py": 5.0, "test_c.py": 300.0, "test_d.py": 40.0, "test_b.py": 0.5})
    assert [i.nodeid for i in items] == ["test_c.py::one", "test_c.py::two", "test_d.py::one", "test_a.py::one",
                                         "test_a.py::two", "test_b.py::one", "test_new.py::one"]


def test_a_record_is_written_slowest_first_and_read_back(tmp_path):
    path = tmp_path / "file_seconds.json"
    path.write_text('{"test_gone.py": 99.0}')
    schedule.record({"test_a.py": 10.04, "test_b.py": 30.0, "test_c.py": 1.0}, path)
    assert list(json.loads(path.read_text()).items()) == [("test_b.py", 30.0), ("test_a.py", 10.0), ("test_c.py", 1.0)]
    assert schedule.read_seconds(path) == {"test_b.py": 30.0, "test_a.py": 10.0, "test_c.py": 1.0}
    assert schedule.read_seconds(tmp_path / "absent.json") == {}


def test_this_sessions_files_run_in_the_recorded_order(request):
    seconds = schedule.read_seconds()
    files = list(dict.fromkeys(item.path.name for item in request.session.items))
    order = [seconds.get(name, 0.0) for name in files]
    assert order == sorted(order, reverse=True), list(zip(files, order))


def test_the_record_names_only_test_files_that_exist():
    # a renamed or removed file would keep its seconds and lose its place in the order without a word
    recorded = schedule.read_seconds()
    assert recorded, "tests/file_seconds.json is missing or empty"
    assert all((schedule.SECONDS_FILE.parent / name).is_file() for name in recorded), sorted(recorded)
