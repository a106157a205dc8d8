import zipfile

import numpy as np
import pytest

from dreamnav_jax.cli import main
from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import dataset, submit
from dreamnav_jax.pairuav.predictions import Predictions, align, load_predictions, save_predictions


def test_round_trip(tmp_path):
    h, r = np.array([1.5, -180.0, 0.0]), np.array([-2.0, 132.0, 0.25])
    path = submit.write_submission(tmp_path / "sub.zip", h, r)
    with zipfile.ZipFile(path) as z:
        assert z.namelist() == ["result.txt"]
        assert z.read("result.txt").decode().splitlines() == ["1.5000 -2.0000", "-180.0000 132.0000", "0.0000 0.2500"]
    h2, r2, warnings = submit.read_submission(path, expected_lines=3)
    np.testing.assert_array_equal(h2, h)
    np.testing.assert_array_equal(r2, r)
    assert warnings == []
    assert not list(tmp_path.glob(".*partial*"))


def test_non_finite_predictions_are_refused(tmp_path):
    with pytest.raises(submit.SubmissionError, match="line 2"):
        submit.write_submission(tmp_path / "sub.zip", [0.0, np.nan], [0.0, 1.0])
    assert not (tmp_path / "sub.zip").exists()


def zip_with(tmp_path, files: dict) -> str:
    path = tmp_path / "sub.zip"
    with zipfile.ZipFile(path, "w") as z:
        for name, text in files.items():
            z.writestr(name, text)
    return path


@pytest.mark.parametrize("files,message", [
    ({"result.txt": "1 2\n3 4\n"}, "2 lines, expected 3"),
    ({"result.txt": "1 2\n3 4\n5 6\n", "extra.txt": ""}, "only result.txt"),
    ({"sub/result.txt": "1 2\n3 4\n5 6\n"}, "only result.txt"),
    ({"result.txt": "1 2\nleft 4\n5 6\n"}, "line 2"),
    ({"result.txt": "1 2\n3\n5 6\n"}, "line 2"),
    ({"result.txt": "1 2\n3 4\n5 inf\n"}, "line 3"),
])
def test_invalid_submissions(tmp_path, files, message):
    with pytest.raises(submit.SubmissionError, match=message):
        submit.read_submission(zip_with(tmp_path, files), expected_lines=3)


def test_comma_separator_and_warnings(tmp_path):
    h, r, warnings = submit.read_submission(zip_with(tmp_path, {"result.txt": "1,2\n190,4\n5,200\n"}), expected_lines=3)
    np.testing.assert_array_equal(h, [1, 190, 5])
    assert len(warnings) == 3 and "comma" in warnings[0]
    h, r, warnings = submit.read_submission(zip_with(tmp_path, {"result.txt": "1 2\n190 4\n5 200\n"}), expected_lines=3)
    assert len(warnings) == 2 and not any("comma" in w for w in warnings)


@pytest.mark.parametrize("text, lines", [
    ("1 2\n3,4\n5 6\n", ["line 2: '3,4'"]),  # a comma where the file's format (line 1) says a space
    ("1,2\n3 4\n5,6\n", ["line 2: '3 4'"]),
    ("1 2\n3, 4\n5  6\n", ["line 2: '3, 4'", "line 3: '5  6'"]),
    ("1,5 2,5\n3 4\n5 6\n", ["line 1: '1,5 2,5'"]),  # decimal commas
])
def test_a_separator_other_than_the_files_one_space_or_comma_is_refused(tmp_path, text, lines):
    with pytest.raises(submit.SubmissionError, match="with a (space|comma) between them, as line 1 has") as e:
        submit.read_submission(zip_with(tmp_path, {"result.txt": text}), expected_lines=3)
    assert all(line in str(e.value) for line in lines)


def test_not_a_zip(tmp_path):
    (tmp_path / "sub.zip").write_text("hello")
    with pytest.raises(submit.SubmissionError, match="not a zip"):
        submit.read_submission(tmp_path / "sub.zip")


def test_align_reorders_by_key(full_root):
    index = dataset.load_index(full_root, "test", progress=False)
    shuffle = np.random.default_rng(0).permutation(len(index))
    h = np.arange(len(index), dtype=np.float32)
    pred = Predictions(h[shuffle], -h[shuffle], index.keys[shuffle], "test")
    h2, r2 = align(pred, index)
    np.testing.assert_array_equal(h2, h)
    np.testing.assert_array_equal(r2, -h)
    with pytest.raises(UserError, match="no prediction for 1 of"):
        align(Predictions(h[1:], h[1:], index.keys[1:], "test"), index)
    dup = np.concatenate([index.keys, index.keys[:1]])
    with pytest.raises(UserError, match="more than once"):
        align(Predictions(np.zeros(len(dup)), np.zeros(len(dup)), dup, "test"), index)


def test_cli_submit_and_score_end_to_end(full_root, tmp_path, capsys):
    index = dataset.load_index(full_root, "test", progress=False)
    gt, _ = dataset.load_labels(index)
    pred_path = tmp_path / "pred.npz"
    save_predictions(pred_path, index, gt[:, 0], gt[:, 1] + 5.0)  # perfect heading, 5 m off in range
    out = tmp_path / "submission.zip"
    assert main(["submit", "--data", str(full_root), "--pred", str(pred_path), "--out", str(out), "--quiet"]) == 0
    assert main(["submit", "--check", str(out), "--data", str(full_root), "--quiet"]) == 0
    assert "valid, 5832 predictions" in capsys.readouterr().out
    # against the official size it is short, and the message says so
    assert main(["submit", "--check", str(out), "--quiet"]) == 2
    assert "expected 2773116" in capsys.readouterr().err
    assert main(["score", "--data", str(full_root), "--submission", str(out), "--quiet"]) == 0
    table = capsys.readouterr().out
    assert " 5.00 " in table and " 0.00 " in table  # MAE_R 5, MAE_H 0
    assert main(["score", "--data", str(full_root), "--pred", str(pred_path), "--quiet"]) == 0


def test_text_keys_beyond_ascii_read_as_the_indexs_utf8_keys(tmp_path):
    keys = np.array(["caf\u00e9-tower/01_02", "\u5854/03_04"])  # a building named in French, one in Chinese
    np.savez(tmp_path / "p.npz", heading_deg=np.zeros(2), range_m=np.ones(2), keys=keys, split=np.str_("test"))
    pred = load_predictions(tmp_path / "p.npz")
    assert pred.keys.tolist() == [k.encode("utf-8") for k in keys]


def test_bad_predictions_file(tmp_path, capsys):
    assert main(["submit", "--data", str(tmp_path), "--pred", str(tmp_path / "none.npz"), "--out", str(tmp_path / "s.zip")]) == 2
    (tmp_path / "p.npz").write_bytes(b"junk")
    with pytest.raises(UserError, match="p.npz"):
        load_predictions(tmp_path / "p.npz")


def test_submissions_that_cannot_be_written_or_unpacked_are_one_line(tmp_path):
    import zipfile

    from dreamnav_jax.pairuav.submit import SubmissionError, read_submission, write_submission

    with pytest.raises(SubmissionError, match="is a folder; name the .zip file to write"):
        write_submission(tmp_path, np.zeros(2), np.zeros(2))
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(SubmissionError, match="a_file is a file, not a folder"):
        write_submission(tmp_path / "a_file" / "sub.zip", np.zeros(2), np.zeros(2))
    bomb = tmp_path / "bomb.zip"  # 10 lines expected; a few kB unpacking to 3 MB
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("result.txt", "0 0\n" * 750_000)
    assert bomb.stat().st_size < 20_000
    with pytest.raises(SubmissionError, match="unpacks to more than 1,664 bytes, more than 10 lines can need"):
        read_submission(bomb, expected_lines=10)
    odd = tmp_path / "bzip2.zip"
    with zipfile.ZipFile(odd, "w", compression=zipfile.ZIP_BZIP2) as z:
        z.writestr("result.txt", "0 0\n")
    data = bytearray(odd.read_bytes())
    for start in (data.find(b"PK\x03\x04"), data.find(b"PK\x01\x02")):  # the method field: 12 (bzip2) -> 99 (AES)
        offset = start + (8 if data[start + 2] == 3 else 10)
        data[offset:offset + 2] = (99).to_bytes(2, "little")
    odd.write_bytes(bytes(data))
    with pytest.raises(SubmissionError, match="result.txt cannot be unpacked"):
        read_submission(odd, expected_lines=1)
    locked = tmp_path / "encrypted.zip"
    with zipfile.ZipFile(locked, "w") as z:
        z.writestr("result.txt", "0 0\n")
    data = bytearray(locked.read_bytes())
    for start in (data.find(b"PK\x03\x04"), data.find(b"PK\x01\x02")):  # general-purpose flag bit 0: encrypted
        offset = start + (6 if data[start + 2] == 3 else 8)
        data[offset] |= 1
    locked.write_bytes(bytes(data))
    with pytest.raises(SubmissionError, match="result.txt cannot be unpacked .*encrypted"):
        read_submission(locked, expected_lines=1)
