import cv2
import numpy as np
import pytest
from abot_devices import FolderSource, open_source
from abot_edge import SourceError


def test_folder_natural_order_gray_and_timestamps(tmp_path):
    for i in (10, 2, 1):
        img = np.full((20, 30), i * 10, np.uint8)
        cv2.imwrite(str(tmp_path / f"f{i}.png"), img)
    (tmp_path / "timestamps.txt").write_text("f1.png 1000\nf2.png 2000\nf10.png 5000\n")
    (tmp_path / "notes.txt").write_text("ignored")
    frames = list(FolderSource(tmp_path))
    assert [f.image[0, 0, 0] for f in frames] == [10, 20, 100]
    assert [f.t_ns for f in frames] == [1000, 2000, 5000]
    assert frames[0].image.shape == (20, 30, 3) and frames[0].image.dtype == np.uint8


def test_unreadable_image_is_counted(tmp_path):
    cv2.imwrite(str(tmp_path / "0.png"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "1.png").write_bytes(b"not a png")
    src = FolderSource(tmp_path)
    assert len(list(src)) == 1 and src.stats["unreadable"] == 1


def test_video_rgb_order(tmp_path):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    for _ in range(5):
        w.write(
            np.dstack([np.full((24, 32), 200, np.uint8), np.zeros((24, 32), np.uint8), np.zeros((24, 32), np.uint8)])
        )
    w.release()
    with open_source(str(path)) as src:
        frames = list(src)
    assert len(frames) == 5
    assert frames[0].image[..., 2].mean() > 150 and frames[0].image[..., 0].mean() < 50  # BGR blue -> RGB blue
    assert [f.t_ns for f in frames] == sorted(f.t_ns for f in frames)


def test_bad_specs(tmp_path):
    with pytest.raises(SourceError, match="no such file"):
        open_source(str(tmp_path / "missing.mp4"))
    with pytest.raises(SourceError, match="webcam:N"):
        open_source("webcam:abc")
    with pytest.raises(SourceError, match="holds no images"):
        FolderSource(tmp_path)
    # a KITTI folder without its calib.txt reads as a plain folder: the error says where the images are
    (tmp_path / "image_0").mkdir()
    cv2.imwrite(str(tmp_path / "image_0" / "000000.png"), np.zeros((8, 8), np.uint8))
    with pytest.raises(SourceError, match=r"sub-folder\(s\) image_0/ do: .*calib.txt"):
        open_source(str(tmp_path))
