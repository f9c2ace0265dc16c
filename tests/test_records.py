"""Run records: strict JSON, secrets redacted, files named in errors, outputs checked early,
folder locks; the statistics helpers."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from avmc.errors import InputError
from avmc.evaluation.records import (
    differences,
    folder_lock,
    prepare_output_dir,
    prepare_output_file,
    read_json,
    write_json,
)
from avmc.evaluation.stats import bootstrap_iqm, iqm, welch


def test_json_is_strict_without_nan(tmp_path):
    path = write_json(tmp_path / "m.json", {"a": float("nan"), "b": [1.0, float("inf")],
                                            "c": np.float64(2.5), "d": np.arange(2)})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": 2.5, "d": [0, 1]}


def test_secrets_never_reach_disk(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-live-1234567890")
    path = write_json(tmp_path / "r.json", {"echo": "Bearer sk-live-1234567890 was refused"})
    assert "sk-live-1234567890" not in path.read_text()
    assert "[redacted]" in path.read_text()


@pytest.mark.parametrize("content, message", [("{broken", "is not valid JSON"),
                                              (b"\xff\xfe", "cannot be read")])
def test_unreadable_json_names_the_file(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(InputError, match=message) as err:
        read_json(path, "result")
    assert str(path) in str(err.value)


def test_outputs_are_checked_before_work(tmp_path):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        prepare_output_dir(a_file)
    with pytest.raises(InputError, match="must end in .mp4, .gif or .png"):
        prepare_output_file(tmp_path / "clip.avi", (".mp4", ".gif", ".png"))
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "ro"
        locked.mkdir(mode=0o500)
        with pytest.raises(InputError, match="not writable"):
            prepare_output_dir(locked)


def test_a_second_process_cannot_take_a_held_folder(tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from avmc.evaluation.records import "
         "folder_lock\nwith folder_lock(sys.argv[1]):\n    print('held', flush=True); "
         "time.sleep(30)", str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(InputError, match=f"in use by avmc process {holder.pid}"), \
                folder_lock(tmp_path):
            pass
    finally:
        holder.kill()
        holder.wait()
    with folder_lock(tmp_path):  # a killed holder leaves no lock behind
        pass


def test_a_lock_that_is_a_link_or_a_fifo_is_refused_and_its_target_kept(tmp_path, capsys):
    """A planted ``.lock`` symlink would have the lock truncate and overwrite its target."""
    import os

    from avmc.cli import main

    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    for name in ("run", "study"):
        (tmp_path / name).mkdir()
        (tmp_path / name / ".lock").symlink_to(victim)
    with pytest.raises(InputError, match="symbolic link"), folder_lock(tmp_path / "run"):
        pass
    assert main(["reproduce", "--scale", "smoke", "--out", str(tmp_path / "study")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "symbolic link" in err[0], err
    assert victim.read_text() == "precious"
    assert not (tmp_path / "study" / "jobs").exists()
    (tmp_path / "fifo").mkdir()
    os.mkfifo(tmp_path / "fifo" / ".lock")
    with pytest.raises(InputError, match="not a regular file"), folder_lock(tmp_path / "fifo"):
        pass


def test_differences_name_nested_keys():
    assert differences({"a": 1, "env": {"x": 1}}, {"a": 1, "env": {"x": 2}}) == ["env.x 1 -> 2"]


def test_iqm_and_its_bootstrap_interval():
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 100.0])
    assert iqm(x) == pytest.approx(np.mean([2.0, 3.0, 4.0, 5.0]))  # the outlier is trimmed
    point, low, high = bootstrap_iqm([x[:4], x[4:]], reps=500, seed=0)
    assert low <= point <= high and high - low > 0
    assert bootstrap_iqm([np.array([1.0, 1.0, 1.0])], reps=50)[1:] == (1.0, 1.0)


def test_welch_needs_two_values_each():
    assert np.isnan(welch([1.0], [1.0, 2.0])[1])
    t, p = welch([1.0, 1.1, 0.9, 1.0], [2.0, 2.1, 1.9, 2.0])
    assert t < 0 and p < 1e-3


def test_the_manifest_records_every_learner_library_installed():
    from importlib import metadata

    from avmc.evaluation.manifest import manifest

    versions = manifest(0, 1.0)["versions"]
    for name in ("stable-baselines3", "sb3-contrib", "jax", "optax", "torch"):
        try:
            installed = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
        assert versions[name] == installed
