"""Payload codecs: round trips, deterministic bytes, one-sentence DecodeErrors, missing poses."""

from __future__ import annotations

import numpy as np
import pytest
from test_mcap_io import assert_payload_equal, payloads

from mlrecon.runtime import messages as m


@pytest.mark.parametrize("topic", list(payloads()))
def test_codec_round_trip_and_deterministic_bytes(topic: str) -> None:
    p = payloads()[topic]
    name, data, _ = m.encode(p, 123_456_789)
    assert name == m.schema_of(type(p))
    assert m.encode(p, 123_456_789)[1] == data
    assert_payload_equal(p, m.decode(name, data))


def test_image_with_row_padding_decodes() -> None:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    a = np.arange(12, dtype=np.uint8).reshape(3, 4)
    padded = np.zeros((3, 6), np.uint8)
    padded[:, :4] = a
    msg = RawImage(width=4, height=3, encoding="mono8", step=6, data=padded.tobytes())
    got = m.decode("foxglove.RawImage", msg.SerializeToString())
    np.testing.assert_array_equal(got.data, a)


@pytest.mark.parametrize(
    ("schema", "build", "pattern"),
    [
        ("foxglove.RawImage", lambda: m.PbCalibration(), "encoding"),
        ("mlrecon.Calibration", lambda: m.PbCalibration(image_to_probe=[1.0] * 5), "16"),
        ("mlrecon.Volume", lambda: m.PbVolume(size=[2, 2, 2], dtype="uint8", data=b"\x00"), "needs 8 bytes"),
        ("foxglove.CameraCalibration", lambda: m.PbCalibration(), "9"),
    ],
)
def test_bad_bytes_raise_one_sentence(schema: str, build, pattern: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(m.DecodeError, match=pattern) as e:
        m.decode(schema, build().SerializeToString())
    assert "\n" not in str(e.value)
    with pytest.raises(m.DecodeError, match="unknown schema"):
        m.decode("acme.Nothing", b"")
    with pytest.raises(m.DecodeError, match="do not parse"):
        m.decode("mlrecon.Scalar", b"\xff\xff\xff")


def test_non_finite_poses_decode_as_missing_and_transforms_refuse() -> None:
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    msg = PoseInFrame(frame_id="camera")
    msg.pose.orientation.w = float("nan")
    assert m.decode("foxglove.PoseInFrame", msg.SerializeToString()).valid is False
    msg.pose.orientation.w = 1.0
    msg.pose.position.x = float("inf")
    assert m.decode("foxglove.PoseInFrame", msg.SerializeToString()).valid is False
    tf = FrameTransform(parent_frame_id="a", child_frame_id="b")
    assert np.allclose(m.decode("foxglove.FrameTransform", tf.SerializeToString()).T, np.eye(4))
    tf.translation.y = float("nan")
    with pytest.raises(m.DecodeError, match="not finite"):
        m.decode("foxglove.FrameTransform", tf.SerializeToString())
