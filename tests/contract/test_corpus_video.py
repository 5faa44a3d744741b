"""Every real video in the corpus: decodes as a stream, container timestamps strictly increase, and the frame
count equals ffmpeg's own decode count (edit lists, VFR, rotation, HDR, 4K, MV-HEVC included)."""

import numpy as np
import pytest

from piv3etl.decode.video import VideoReader, count_frames, output_size

pytestmark = [pytest.mark.corpus, pytest.mark.slow]
ROTATED = {"with-gps.mov": (320, 568), "portrait_4k60.mp4": (2160, 3840), "dolbyVision-hdr.MOV": (720, 1280)}


def videos(corpus):
    return sorted(p for p in corpus.rglob("*") if p.suffix.lower() in (".mp4", ".mov"))


def test_every_corpus_video_streams_with_monotonic_container_timestamps(corpus):
    checked = 0
    for path in videos(corpus):
        with VideoReader(path, max_side=320) as reader:
            pts, shapes = [], set()
            for frame in reader.frames():
                pts.append(frame.pts_s)
                shapes.add(frame.image.shape)
        assert reader.error is None, (path.name, reader.error)
        assert len(pts) == count_frames(path), path.name
        assert np.all(np.diff(pts) > 0), path.name
        w, h = output_size(reader.info, 320)
        assert shapes == {(h, w, 3)}, path.name
        if path.name in ROTATED:
            assert (reader.info.width, reader.info.height) == ROTATED[path.name]
        checked += 1
    assert checked >= 20


def test_corpus_videos_through_the_pipeline(corpus, tmp_path):
    import shutil

    from piv3etl.config import IngestConfig
    from piv3etl.ingest.run import ingest_in_process
    from piv3etl.store.manifest import Manifests
    from piv3etl.store.verify import verify_store

    root = tmp_path / "in"
    shutil.copytree(corpus / "video", root / "video")  # a temp copy; the corpus never enters the repo
    store = tmp_path / "store"
    summary = ingest_in_process(root, store, IngestConfig.from_dict({"video": {"max_side": 160}}))
    videos = Manifests(store / "manifests").read("videos").to_pylist()
    assert len(videos) == len(videos_in := sorted((root / "video").iterdir())) == summary["counts"]["videos_written"]
    assert all(v["frame_count"] > 0 and v["decode_error"] is None for v in videos), videos_in
    assert verify_store(store).ok
