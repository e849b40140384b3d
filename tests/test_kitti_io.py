"""KITTI label / velodyne / image / split I/O: the shared frames, round trips, named errors, fuzzing."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmfiou_ref.data import kitti
from cmfiou_ref.data.kitti import KittiFormatError, KittiObject

from tests._kitti_paths import kitti_samples_dir
from tests._fuzz import write_corrupted

SAMPLES = kitti_samples_dir()
needs_samples = pytest.mark.skipif(SAMPLES is None, reason="KITTI sample frames (../shared/data/kitti_samples) not found")

FUZZ = settings(derandomize=True, max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


@needs_samples
@pytest.mark.parametrize("fid,count", [("000000", 115384), ("000001", 120268), ("000002", 126891)])
def test_shared_velodyne_counts(fid, count):
    pts = kitti.read_velodyne(kitti.frame_path(SAMPLES, "velodyne", fid))
    assert pts.shape == (count, 4) and pts.dtype == np.float32


@needs_samples
@pytest.mark.parametrize("fid", ["000000", "000001", "000002"])
def test_shared_labels_equal_file_fields(fid):
    path = kitti.frame_path(SAMPLES, "label_2", fid)
    objs = kitti.read_label(path)
    with open(path) as f:
        rows = [line.split() for line in f if line.strip()]
    assert len(objs) == len(rows) > 0
    for o, r in zip(objs, rows):
        assert o.type == r[0]
        assert o.fields()[1:] == [float(t) for t in r[1:]]
    arr = kitti.label_arrays(objs)
    # dimensions are l, h, w (OpenPCDet) while the file says h w l
    np.testing.assert_array_equal(arr["dimensions"][:, 0], [float(r[10]) for r in rows])
    np.testing.assert_array_equal(arr["dimensions"][:, 1], [float(r[8]) for r in rows])
    np.testing.assert_array_equal(arr["dimensions"][:, 2], [float(r[9]) for r in rows])
    assert "score" not in arr


@needs_samples
def test_shared_000000_worked_example():
    (ped,) = kitti.read_label(kitti.frame_path(SAMPLES, "label_2", "000000"))
    assert ped == KittiObject("Pedestrian", 0.0, 0, -0.2, (712.4, 143.0, 810.73, 307.92), 1.89, 0.48, 1.2,
                              (1.84, 1.47, 8.41), 0.01)
    img = kitti.read_image(kitti.frame_path(SAMPLES, "image_2", "000000"))
    assert img.shape == (370, 1224, 3) and img.dtype == np.uint8
    with pytest.raises(KittiFormatError, match="image size"):
        kitti.read_image(kitti.frame_path(SAMPLES, "image_2", "000000"), expected_shape=(375, 1242))


def test_label_round_trip_exact_and_scores(tmp_path):
    objs = [KittiObject("Car", 0.1, 1, -1.234567890123, (1.5, 2.25, 300.0, 200.125), 1.5, 1.6, 3.9,
                        (1.0, 1.7, 20.000000001), 0.3, 0.987654321),
            KittiObject("Cyclist", 0.0, 0, 0.5, (10.0, 20.0, 30.0, 40.0), 1.7, 0.6, 1.8, (-3.0, 1.6, 9.0), -3.1, 0.5)]
    p = tmp_path / "r.txt"
    kitti.write_label(p, objs)
    assert kitti.read_label(p) == objs
    arr = kitti.label_arrays(objs)
    np.testing.assert_array_equal(arr["score"], [0.987654321, 0.5])
    kitti.write_label(p, arr)
    assert kitti.read_label(p) == objs
    kitti.write_label(p, objs, decimals=2)
    assert p.read_text().splitlines()[0] == "Car 0.10 1 -1.23 1.50 2.25 300.00 200.12 1.50 1.60 3.90 1.00 1.70 20.00 0.30 0.99"
    kitti.write_label(p, [])
    assert kitti.read_label(p) == [] and kitti.label_arrays([])["bbox"].shape == (0, 4)


LINE = "Pedestrian 0.00 0 -0.20 712.40 143.00 810.73 307.92 1.89 0.48 1.20 1.84 1.47 8.41 0.01\n"


@pytest.mark.parametrize("text,line,msg", [
    (LINE + "Car 0 0 0 1 2 3 4 5 6 7 8 9 10\n", 2, "expected 15 fields"),
    (LINE.replace("8.41", "abc"), 1, "field z: expected a number"),
    (LINE.replace("8.41", "nan"), 1, "field z: expected a finite number"),
    (LINE.replace("1.89", "inf"), 1, "field h: expected a finite"),
    (LINE.replace(" 0 -0.20", " 0.5 -0.20"), 1, "field occluded: expected an integer"),
    ("\n" + LINE + LINE.strip() + " 0.9\n", 3, "score field on some lines only"),
    (LINE.replace("Pedestrian", "3.5"), 1, "field type"),
    ("Car \xe9 0\n", 1, "non-ASCII"),
])
def test_label_errors_name_file_and_line(tmp_path, text, line, msg):
    p = tmp_path / "bad.txt"
    p.write_bytes(text.encode("latin-1"))
    with pytest.raises(KittiFormatError, match=msg) as e:
        kitti.read_label(p)
    assert str(e.value).startswith(f"{p}:{line}:") and e.value.line == line


def test_velodyne_round_trip_and_truncation(tmp_path):
    pts = np.arange(40, dtype=np.float32).reshape(10, 4) / 7
    p = tmp_path / "v.bin"
    kitti.write_velodyne(p, pts)
    np.testing.assert_array_equal(kitti.read_velodyne(p), pts)
    kitti.write_velodyne(p, np.zeros((0, 4), np.float32))
    assert kitti.read_velodyne(p).shape == (0, 4)
    p.write_bytes(pts.tobytes()[:-3])
    with pytest.raises(KittiFormatError, match="not a multiple of 16") as e:
        kitti.read_velodyne(p)
    assert str(e.value).startswith(f"{p}:0:")
    bad = pts.copy()
    bad[3, 1] = np.nan
    p.write_bytes(bad.tobytes())
    with pytest.raises(KittiFormatError, match="point 3"):
        kitti.read_velodyne(p)
    with pytest.raises(ValueError, match="finite"):
        kitti.write_velodyne(p, bad)


def test_image_round_trip_and_errors(tmp_path):
    img = (np.arange(5 * 7 * 3) % 251).astype(np.uint8).reshape(5, 7, 3)
    p = tmp_path / "i.png"
    kitti.write_image(p, img)
    np.testing.assert_array_equal(kitti.read_image(p, expected_shape=(5, 7)), img)
    p.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(KittiFormatError, match="not a decodable image"):
        kitti.read_image(p)
    p.write_bytes(b"")
    with pytest.raises(KittiFormatError, match="not a decodable image"):
        kitti.read_image(p)


def _png_with_header(width, height):
    """A PNG whose (valid, CRC-correct) IHDR claims width x height 8-bit RGB, with almost no data."""
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00" * 10)) + chunk(b"IEND", b""))


def test_image_header_beyond_opencv_pixel_limit_is_a_named_error(tmp_path):
    # OpenCV raises cv2.error (not a ValueError) for headers over CV_IO_MAX_IMAGE_PIXELS
    from cmfiou_ref.data.depth_completion import read_depth_png

    p = tmp_path / "huge.png"
    p.write_bytes(_png_with_header(100000, 100000))
    with pytest.raises(KittiFormatError, match="not a decodable image") as e:
        kitti.read_image(p)
    assert str(e.value).startswith(f"{p}:0:")
    with pytest.raises(KittiFormatError, match="not a decodable image"):
        read_depth_png(p)


def test_velodyne_num_features_validated(tmp_path):
    p = tmp_path / "v.bin"
    kitti.write_velodyne(p, np.ones((2, 4), np.float32))
    for bad in (0, -4, 2.5, True):
        with pytest.raises(ValueError, match="num_features"):
            kitti.read_velodyne(p, num_features=bad)
    assert kitti.read_velodyne(p, num_features=8).shape == (1, 8)


def test_split_files(tmp_path):
    p = tmp_path / "train.txt"
    kitti.write_split(p, [0, 3, "000007"])
    assert p.read_text() == "000000\n000003\n000007\n"
    assert kitti.read_split(p) == ["000000", "000003", "000007"]
    p.write_text("000001\n00x002\n")
    with pytest.raises(KittiFormatError, match=r":2: expected a frame id"):
        kitti.read_split(p)


@FUZZ
@given(data=st.binary(max_size=300))
def test_fuzz_label_random_bytes(tmp_path, data):
    p = tmp_path / "f.txt"
    p.write_bytes(data)
    try:
        objs = kitti.read_label(p)
    except KittiFormatError as e:
        assert str(e).startswith(str(p) + ":")
    else:
        assert all(np.isfinite(o.fields()[1:]).all() for o in objs)


@FUZZ
@given(cut=st.integers(0, len(LINE) - 1), junk=st.sampled_from(["", "nan", "x", " 1", "\x00", "-", "1e999"]))
def test_fuzz_label_corrupted_line(tmp_path, cut, junk):
    p = tmp_path / "f.txt"
    p.write_bytes((LINE + LINE[:cut] + junk + LINE[cut:]).encode())
    try:
        objs = kitti.read_label(p)
    except KittiFormatError as e:
        assert str(e).startswith(str(p) + ":2:")
    else:
        assert len(objs) == 2


@FUZZ
@given(n=st.integers(0, 48))
def test_fuzz_velodyne_truncated(tmp_path, n):
    p = tmp_path / "v.bin"
    p.write_bytes(np.ones((3, 4), np.float32).tobytes()[:n])
    if n % 16:
        with pytest.raises(KittiFormatError, match="not a multiple"):
            kitti.read_velodyne(p)
    else:
        assert kitti.read_velodyne(p).shape == (n // 16, 4)


def _png_bytes():
    import cv2
    ok, buf = cv2.imencode(".png", (np.arange(8 * 9 * 3) % 256).astype(np.uint8).reshape(8, 9, 3))
    return buf.tobytes()


PNG = _png_bytes()


@FUZZ
@given(cut=st.integers(0, len(PNG)), pos=st.integers(0, len(PNG) - 1), byte=st.integers(0, 255))
def test_fuzz_image_corrupted(tmp_path, cut, pos, byte):
    p = write_corrupted(tmp_path / "i.png", PNG, pos, byte, cut)
    try:
        img = kitti.read_image(p, expected_shape=(8, 9))
    except KittiFormatError as e:
        assert str(e).startswith(str(p) + ":0:")
    else:
        assert img.shape == (8, 9, 3) and img.dtype == np.uint8


@FUZZ
@given(data=st.binary(max_size=200))
def test_fuzz_split_random_bytes(tmp_path, data):
    p = tmp_path / "s.txt"
    p.write_bytes(data)
    try:
        ids = kitti.read_split(p)
    except KittiFormatError as e:
        assert str(e).startswith(str(p) + ":")
    else:
        assert all(i.isdigit() for i in ids)
