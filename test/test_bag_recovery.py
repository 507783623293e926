"""Bad clouds inside good bags and recordings cut short: ``rolls replay`` / ``rolls labels`` /
the paired-scan reader skip and name a cloud the adapter rejects; a truncated mcap or sqlite3
bag gives the messages before the damage (``rolls bag-check`` says what is left)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from simdata import make_sim_bag
from test_node_support import bag_messages, bag_raw, random_checkpoint

from rolls_core.cli import main as rolls
from rolls_core.data import LabelsConfig, RollsDataset, build_cache
from rolls_core.data.bags import iter_paired_scans
from rolls_core.data.recovery import BagReader, bag_report

BAD_INDEX = 2


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt")


def with_bad_cloud(src: Path, out: Path, topic: str = "/radar/points", index: int = BAD_INDEX) -> int:
    """A copy of the rosbag2 ``src`` whose ``index``-th cloud on ``topic`` declares a point_step of
    8 bytes for its 20 bytes of fields (the adapter rejects it); returns that cloud's stamp (ns)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([src], default_typestore=store) as reader, Writer(out, version=9) as writer:
        conns, k, stamp = {}, -1, None
        for conn, t, raw in reader.messages():
            if conn.topic not in conns:
                conns[conn.topic] = writer.add_connection(conn.topic, conn.msgtype, typestore=store)
            if conn.topic == topic:
                k += 1
                if k == index:
                    msg = reader.deserialize(raw, conn.msgtype)
                    msg.point_step = 8
                    raw = store.serialize_cdr(msg, conn.msgtype)
                    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            writer.write(conns[conn.topic], t, raw)
    return stamp


@pytest.fixture(scope="module")
def bad_bag(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad")
    out = tmp / "one_bad"
    stamp = with_bad_cloud(make_sim_bag(tmp, frames=6, seed=3), out)
    return out, stamp


def test_replay_skips_the_bad_cloud_names_it_and_exits_0(bad_bag, ckpt, tmp_path, capsys):
    bag, stamp = bad_bag
    radar = bag_raw(bag, "/radar/points")
    assert rolls(["replay", "--bag", str(bag), "--out", str(tmp_path / "out"), "--checkpoint", str(ckpt)]) == 0
    out = capsys.readouterr().out
    skipped = [line for line in out.splitlines() if line.startswith("skipped")]
    assert skipped == [f"skipped /radar/points #{BAD_INDEX} (stamp {stamp / 1e9:.6f}): bad_cloud: "
                       + skipped[0].split(": bad_cloud: ", 1)[1]]
    assert "point_step" in skipped[0] and str(bag) not in skipped[0]  # the reason, the input named once above
    assert f"replayed {len(radar) - 1} of {len(radar)} radar clouds" in out
    grids = [s for s, _ in bag_messages(tmp_path / "out", "/rolls/occupancy")]
    assert len(grids) == len(radar) - 1 and stamp not in grids


def test_paired_scans_and_labels_skip_the_bad_cloud(bad_bag, tmp_path, capsys):
    bag, stamp = bad_bag
    report: dict = {}
    indices = [s.index for s in iter_paired_scans(bag, LabelsConfig(), report)]
    assert BAD_INDEX not in indices and len(indices) == report["paired"] - 1
    (entry,) = report["skipped_clouds"]
    assert (entry["topic"], entry["index"], entry["stamp_ns"]) == ("/radar/points", BAD_INDEX, stamp)
    assert rolls(["labels", "--bag", str(bag), "--out", str(tmp_path / "cache"), "--no-progress",
                  "queries.num_queries=64"]) == 0
    out = capsys.readouterr().out
    assert f"{len(indices)} frames from 1 bag(s)" in out
    assert out.count(f"skipped /radar/points #{BAD_INDEX} (stamp {stamp / 1e9:.6f}): ") == 1
    assert out.count(str(bag)) == 1


def test_a_bad_lidar_cloud_drops_the_scans_paired_with_it(tmp_path):
    from test_data_bags import MS, small_cfg, write_bag

    good = write_bag(tmp_path / "good", [100 * MS, 200 * MS, 300 * MS], [100 * MS, 200 * MS, 300 * MS])
    stamp = with_bad_cloud(good, tmp_path / "bad_lidar", topic="/lidar/points", index=1)
    report: dict = {}
    assert [s.index for s in iter_paired_scans(tmp_path / "bad_lidar", small_cfg(), report)] == [0, 2]
    assert [(e["topic"], e["index"], e["stamp_ns"]) for e in report["skipped_clouds"]] == [
        ("/lidar/points", 1, stamp)]


def truncated(src: Path, out: Path, fraction: float) -> Path:
    """A copy of the rosbag2 ``src`` whose storage file keeps its first ``fraction`` of bytes."""
    shutil.copytree(src, out)
    (f,) = [p for p in out.iterdir() if p.suffix in (".mcap", ".db3")]
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * fraction)])
    return out


@pytest.fixture(scope="module")
def full_bag(tmp_path_factory):
    return make_sim_bag(tmp_path_factory.mktemp("full"), frames=10, seed=4)


@pytest.fixture(scope="module")
def half_bag(full_bag, tmp_path_factory):
    # just past half: at exactly half the cut keeps no whole record of the chunk it splits
    return truncated(full_bag, tmp_path_factory.mktemp("half") / full_bag.name, 0.55)  # same name: same frame ids


def test_truncated_mcap_gives_the_messages_before_the_cut(full_bag, half_bag):
    with BagReader(full_bag) as reader:
        full = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    with BagReader(half_bag) as reader:
        rec = reader.recovery
        got = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    assert 0 < len(got) < len(full) and got == full[: len(got)]  # a prefix of the recording, byte for byte
    assert rec["messages"] == len(got) and (rec["start_ns"], rec["end_ns"]) == (got[0][1], got[-1][1])
    assert "no valid footer" in rec["damage"] and "kept from the chunk it splits" in rec["damage"]


def test_replay_of_a_half_mcap_processes_the_scans_before_the_cut(full_bag, half_bag, ckpt, tmp_path, capsys):
    radar = len(bag_raw(full_bag, "/radar/points"))
    assert rolls(["replay", "--bag", str(half_bag), "--out", str(tmp_path / "out"), "--checkpoint", str(ckpt)]) == 0
    out = capsys.readouterr().out
    grids = bag_messages(tmp_path / "out", "/rolls/occupancy")
    assert len(grids) >= 0.4 * radar, (len(grids), radar)
    assert f"replayed {len(grids)} of {len(grids)} radar clouds" in out
    (line,) = [x for x in out.splitlines() if x.startswith("recovery: damaged mcap bag")]
    assert "recovered" in line and "messages over" in line


def test_labels_of_a_half_mcap_caches_the_frames_before_the_cut(full_bag, half_bag, tmp_path, capsys):
    cfg = LabelsConfig()
    cfg.queries.num_queries = 64
    full = build_cache([full_bag], tmp_path / "full", cfg, progress=False, log=lambda m: None)
    assert rolls(["labels", "--bag", str(half_bag), "--out", str(tmp_path / "half"), "--no-progress",
                  "queries.num_queries=64"]) == 0
    assert "recovery: damaged mcap bag" in capsys.readouterr().out
    manifest = json.loads((tmp_path / "half" / "manifest.json").read_text())
    cut = manifest["bags"][0]["recovery"]["end_ns"]
    a, b = RollsDataset(tmp_path / "full"), RollsDataset(tmp_path / "half")
    before = [i for i in range(len(a)) if a.frame(i)["stamps"].max() <= cut]
    assert len(b) == len(before) >= 1 and full["frames"] > len(b)
    for i in before:  # the same frames as from the whole recording
        fa, fb = a.frame(i), b.frame(i)
        assert fa["frame_id"] == fb["frame_id"]
        np.testing.assert_array_equal(fa["radar"], fb["radar"])
        np.testing.assert_array_equal(fa["queries"], fb["queries"])


def test_damaged_sqlite3_bag_recovers_what_sqlite_reads(tmp_path):
    full = make_sim_bag(tmp_path, frames=6, seed=3, storage="sqlite3")
    half = truncated(full, tmp_path / "half", 0.5)
    with BagReader(full) as reader:
        want = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    with BagReader(half) as reader:
        got = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
        assert reader.recovery["messages"] == len(got) and "its header says" in reader.recovery["damage"]
    assert 0 < len(got) < len(want) and got == want[: len(got)]
    assert not list(Path(tmp_path).glob("rolls-recover-*"))


def test_bag_check_reports_healthy_recoverable_and_unreadable(full_bag, half_bag, tmp_path, capsys):
    assert rolls(["bag-check", str(full_bag)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{full_bag}: healthy mcap bag,") and "damage" not in out
    assert "/radar/points" in out and "sensor_msgs/msg/PointCloud2" in out
    assert rolls(["bag-check", str(half_bag), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    whole = bag_report(full_bag)
    assert report["status"] == "recoverable" and report["damage"]
    assert 0 < report["topics"]["/radar/points"]["messages"] < whole["topics"]["/radar/points"]["messages"]
    assert report["start_ns"] == whole["start_ns"] and report["end_ns"] < whole["end_ns"]
    cut = truncated(full_bag, tmp_path / "cut", 0.0)
    assert rolls(["bag-check", str(cut)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.count(str(cut)) == 1 and "unreadable" in err


def test_eval_skips_the_bad_cloud_and_names_it_once(bad_bag, ckpt, tmp_path, capsys):
    bag, stamp = bad_bag
    assert rolls(["eval", "--checkpoint", str(ckpt), "--bag", str(bag), "--out", str(tmp_path / "report"),
                  "--quiet", "--no-figures", "--max-frames", "2"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if "skipped" in line]
    assert len(lines) == 1 and f"#{BAD_INDEX} (stamp {stamp / 1e9:.6f})" in lines[0] and "point_step" in lines[0]
    report = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert len(report["skipped_clouds"][bag.name]) == 1
