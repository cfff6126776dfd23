"""The generated protobuf code is what ``make proto`` makes from proto/ now (stale code fails here)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def _generator():
    spec = importlib.util.spec_from_file_location("proto_generate", ROOT / "proto" / "generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_generated_code_is_up_to_date(tmp_path):
    fresh = {p.name: p.read_text() for p in _generator().generate(tmp_path)}
    committed_dir = ROOT / "services" / "common" / "pb"
    committed = {p.name: p.read_text() for p in committed_dir.iterdir() if p.suffix in (".py", ".pyi")}
    assert sorted(fresh) == sorted(committed), "generated files differ from services/common/pb: run `make proto`"
    stale = [name for name in fresh if fresh[name] != committed[name]]
    assert not stale, f"stale generated code {stale}: run `make proto`"


def test_generated_modules_import_as_a_package():
    from arcoord.common.pb import bus_pb2, control_pb2, control_pb2_grpc

    frame = bus_pb2.Frame(width=2, height=1, gray8=b"\x00\xff")
    assert bus_pb2.Frame.FromString(frame.SerializeToString()).gray8 == b"\x00\xff"
    assert control_pb2_grpc.ControlStub and control_pb2.StatsReply


def test_messages_pickle_under_their_real_module():
    """Results holding messages cross process boundaries (the simulated devices of the benchmarks)."""
    import pickle

    from arcoord.common.pb import bus_pb2

    pose = bus_pb2.SelectedPose(source="orbslam3")
    pose.header.trace.add(service="gateway", event="pose_sent", stamp_ns=7)
    assert bus_pb2.SelectedPose.__module__ == "arcoord.common.pb.bus_pb2"
    assert pickle.loads(pickle.dumps(pose)) == pose
