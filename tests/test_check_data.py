"""`dreamnav check-data` catches each kind of bad input, names the file, and exits non-zero on errors."""

import json

import numpy as np
import pytest

from dreamnav_jax.cli import main
from dreamnav_jax.errors import DataError
from dreamnav_jax.pairuav import dataset
from dreamnav_jax.pairuav.check import check_data, format_report
from dreamnav_jax.synth import layout


def kinds(root):
    return {p.kind for r in check_data(root, progress=False) for p in r.problems}


def rewrite(root, name, **changes):
    path = root / "train" / "0001" / name
    record = json.loads(path.read_text())
    record.update(changes)
    path.write_text(json.dumps(record))


def test_clean_data_passes(small_root, capsys):
    assert main(["check-data", str(small_root), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "no problems found" in out
    assert "train" in out and "9" in out


def test_full_data_report_counts(full_root):
    reports = check_data(full_root, progress=False)
    by_split = {r.split: r for r in reports}
    assert (by_split["train"].buildings, by_split["train"].images, by_split["train"].pairs) == (3, 162, 8748)
    assert by_split["test"].labelled_pairs == 0 and by_split["test"].pairs == 5832
    assert not [p for r in reports for p in r.problems]


def test_missing_root(tmp_path, capsys):
    assert main(["check-data", str(tmp_path / "nowhere"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "nowhere" in err and "does not exist" in err and "Traceback" not in err
    assert main(["check-data", str(tmp_path), "--quiet"]) == 2
    assert "no PairUAV split found" in capsys.readouterr().err


def test_corrupt_and_missing_images(small_root, capsys):
    (small_root / "train_tour/0001/image-02.jpeg").write_bytes(b"\xff\xd8 not really a jpeg")
    (small_root / "train_tour/0001/image-03.jpeg").unlink()
    assert kinds(small_root) == {"image_unreadable", "image_missing"}
    assert main(["check-data", str(small_root), "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "train_tour/0001/image-02.jpeg" in out and "train_tour/0001/image-03.jpeg" in out


def test_malformed_json(small_root):
    (small_root / "train/0001/01_02.json").write_text('{"image_a": "0001/image-01.jpeg", ')
    rewrite(small_root, "01_03.json", image_b=None)
    rewrite(small_root, "02_01.json", heading_num="left")
    path = small_root / "train/0001/02_02.json"
    record = json.loads(path.read_text())
    del record["range_num"]
    path.write_text(json.dumps(record))
    reports = check_data(small_root, progress=False)
    found = {(p.kind, p.path) for p in reports[0].problems}
    assert ("json_parse", "train/0001/01_02.json") in found
    assert ("json_schema", "train/0001/01_03.json") in found
    assert ("json_schema", "train/0001/02_01.json") in found
    assert ("json_schema", "train/0001/02_02.json") in found
    # the index refuses to build, and names a bad file
    with pytest.raises(DataError, match=r"train/0001/01_02\.json.*does not parse"):
        dataset.load_index(small_root, "train", progress=False)


@pytest.mark.parametrize("heading,range_m", [(181, 0), (-180.5, 0), (0, 132.5), (0, -200), (float("nan"), 0)])
def test_label_out_of_range(small_root, heading, range_m):
    rewrite(small_root, "01_02.json", heading_num=heading, range_num=range_m)
    assert "label_range" in kinds(small_root)
    with pytest.raises(DataError, match=r"01_02\.json.*outside"):
        dataset.load_index(small_root, "train", progress=False)


@pytest.mark.parametrize("path", ["../../etc/passwd", "/etc/passwd", "0001/../../secret.jpeg"])
def test_path_escaping_the_root(small_root, path):
    rewrite(small_root, "01_02.json", image_a=path)
    report = check_data(small_root, progress=False)[0]
    assert [(p.kind, p.path) for p in report.errors] == [("path_escape", "train/0001/01_02.json")]


def test_label_disagreeing_with_closed_form(small_root, capsys):
    rewrite(small_root, "01_02.json", heading_num=-16)  # the closed form says +16
    rewrite(small_root, "02_03.json", range_num=2.5)  # and -2.5 here
    report = check_data(small_root, progress=False)[0]
    assert sorted(p.path for p in report.errors if p.kind == "label_mismatch") == \
        ["train/0001/01_02.json", "train/0001/02_03.json"]
    assert main(["check-data", str(small_root), "--quiet"]) == 1
    assert "label_mismatch" in capsys.readouterr().out


def test_plus_and_minus_180_both_agree(tmp_path):
    layout.write_building(tmp_path, "train", "0001", {f: np.zeros((8, 8, 3), np.uint8) for f in (2, 11)})
    rewrite(tmp_path, "02_11.json", heading_num=-180)  # published labels use both signs
    assert "label_mismatch" not in kinds(tmp_path)


def test_incomplete_building_is_a_warning(small_root, capsys):
    (small_root / "train/0001/03_01.json").unlink()
    report = check_data(small_root, progress=False)[0]
    assert [p.kind for p in report.problems] == ["incomplete_building"] and not report.errors
    assert main(["check-data", str(small_root), "--quiet"]) == 0
    assert "warning" in capsys.readouterr().out


def test_format_report_lists_kinds(small_root):
    (small_root / "train/0001/01_02.json").write_text("nope")
    text = format_report(check_data(small_root, progress=False))
    assert "json_parse" in text and "train/0001/01_02.json" in text


def test_a_hidden_folder_of_data_and_a_pair_across_two_buildings_are_named(small_root, capsys):
    import shutil

    from conftest import colour_frames

    layout.write_building(small_root, "train", "0002", colour_frames([1, 2, 3]))
    shutil.copytree(small_root / "train" / "0002", small_root / "train" / ".0003")  # a building hidden by its name
    rewrite(small_root, "01_02.json", image_b="0002/image-02.jpeg")
    report = check_data(small_root, progress=False)[0]
    found = {(p.kind, p.path) for p in report.problems}
    assert ("hidden_folder", "train/.0003") in found and ("cross_building_pair", "train/0001/01_02.json") in found
    # (0001 now counts 0002's image among its own, so its pairs look incomplete too)
    assert {p.kind for p in report.problems} == {"hidden_folder", "cross_building_pair", "incomplete_building"}
    assert main(["check-data", str(small_root), "--quiet"]) == 0  # warnings: the index still loads
    out = capsys.readouterr().out
    assert "cross_building_pair" in out and "hidden_folder" in out
