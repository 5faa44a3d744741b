"""Contract tests on real files written by others (../shared/corpus, read-only; skipped when absent)."""

from datetime import datetime

import numpy as np
import pytest
import rawpy

from piv3etl.config import IngestConfig, RawConfig, StoreConfig
from piv3etl.decode.image import decode_image
from piv3etl.decode.raw import decode_raw, develop_params, postprocess_kwargs
from piv3etl.errors import NoRawDataError
from piv3etl.ingest.discovery import describe_file
from piv3etl.ingest.run import ingest_in_process
from piv3etl.store.manifest import Manifests
from piv3etl.store.verify import verify_store
from piv3etl.store.zarr_store import ArrayStore

pytestmark = [pytest.mark.corpus, pytest.mark.slow]

RAWS = {  # file → (format, camera, capture time from its own header)
    "dng/Blackmagic.dng": ("dng", "unknown", None),
    "dng/canon_eos_6d.dng": ("dng", "canon", datetime(2019, 6, 6, 7, 29, 51)),
    "dng/colorchart.dng": ("dng", "canon", None),
    "raw_other/Nikon_uncompressed.nef": ("nef", "unknown", datetime(2021, 1, 11, 11, 18, 19)),
}
CR2S = {
    "raw_cr2/exiftool_CanonRaw.cr2": ("Canon EOS 350D DIGITAL", datetime(2005, 8, 3, 18, 59, 18)),
    "raw_cr2/hachoir_canon.raw.cr2": ("Canon EOS REBEL T5i", datetime(2015, 11, 15, 13, 35, 29)),
}


@pytest.mark.parametrize("rel", sorted(RAWS))
def test_raw_identified_decoded_like_rawpy_and_mosaic_round_trips(corpus, rel, tmp_path):
    path = corpus / rel
    fmt, camera, when = RAWS[rel]
    item = describe_file(corpus, path)
    assert (item.format, item.camera, item.status, item.capture_time) == (fmt, camera, "ok", when)
    cfg = RawConfig()
    ours = decode_raw(path, cfg)
    with rawpy.imread(str(path)) as raw:
        bare = raw.postprocess(**postprocess_kwargs(develop_params(cfg)))
        visible = raw.raw_image_visible.copy()
    assert ours.image.shape == bare.shape and np.array_equal(ours.image, bare)
    store = ArrayStore.open(tmp_path / "s")
    with store.stage("images/unknown/x/y-0123456789", {}, StoreConfig()) as staged:
        dims = ("y", "x") if ours.mosaic.ndim == 2 else ("y", "x", "c")
        staged.write("mosaic", ours.mosaic, kind="mosaic", dims=dims)
        staged.commit()
    back = store.open_array("images/unknown/x/y-0123456789/mosaic")[...]
    assert back.dtype == np.uint16 and np.array_equal(back, visible)


@pytest.mark.parametrize("rel", sorted(CR2S))
def test_header_only_cr2_identified_as_canon_and_fails_clearly(corpus, rel):
    path = corpus / rel
    model, when = CR2S[rel]
    item = describe_file(corpus, path)
    assert (item.format, item.camera, item.camera_source, item.make, item.model) == (
        "cr2",
        "canon",
        "metadata",
        "Canon",
        model,
    )
    assert item.capture_time == when
    assert item.status == "failed" and item.error_type == "NoRawDataError"
    assert "no raw image data" in item.error_message and rel.split("/")[-1] in item.error_message
    # LibRaw agrees, and its error maps to the same class.
    with pytest.raises(NoRawDataError, match="no raw image data"):
        decode_raw(path, RawConfig())


def test_every_corpus_file_gets_a_format_and_nothing_raises(corpus):
    for path in sorted(p for p in corpus.rglob("*") if p.is_file()):
        item = describe_file(corpus, path)
        assert item.format != "" and len(item.sha256) == 64
        if path.suffix.lower() in (".mp4", ".mov"):
            assert item.format in ("mp4", "mov") and item.role == "video", path
        if path.suffix == ".conf":
            assert item.format == "zed_conf" and item.camera == "zed", path
        if path.suffix.lower() in (".jpg", ".png"):
            assert item.status == "ok", (path, item.error_message)


def test_corpus_jpeg_and_png_decode(corpus):
    for rel, shape in [
        ("rgbd/open3d_rgbd/color/00000.jpg", (480, 640, 3)),
        ("stereo/motorcycle_left.png", (500, 741, 3)),
    ]:
        img = decode_image(corpus / rel)
        assert img.shape == shape and img.dtype == np.uint8
    depth = decode_image(corpus / "rgbd/open3d_rgbd/depth/00000.png")
    assert depth.dtype == np.uint16 and depth.shape == (480, 640) and depth.max() == 2702


def test_ingest_of_the_raw_corpus_folders(corpus, tmp_path):
    """The real raws through the whole pipeline: DNG/NEF ingested, CR2 failures recorded, verify clean."""
    import shutil

    root = tmp_path / "in"
    for sub in ("dng", "raw_cr2", "raw_other"):
        shutil.copytree(corpus / sub, root / sub)  # a temp copy; the corpus never enters the repo
    store = tmp_path / "store"
    summary = ingest_in_process(root, store, IngestConfig())
    m = Manifests(store / "manifests")
    images = {r["source_path"] for r in m.read("images").to_pylist()}
    assert images == {
        "dng/Blackmagic.dng",
        "dng/canon_eos_6d.dng",
        "dng/colorchart.dng",
        "raw_other/Nikon_uncompressed.nef",
    }
    failures = {r["path"]: r for r in m.read("failures").to_pylist()}
    assert set(failures) == set(CR2S)
    assert all(f["error_type"] == "NoRawDataError" for f in failures.values())
    inputs = {r["path"]: r for r in m.read("inputs").to_pylist()}
    assert inputs["raw_cr2/exiftool_CanonRaw.cr2"]["make"] == "Canon"
    assert inputs["raw_cr2/exiftool_CanonRaw.cr2"]["model"] == "Canon EOS 350D DIGITAL"
    assert summary["status"] == "completed_with_failures"
    assert verify_store(store).ok
