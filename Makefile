# Two commands on a fresh machine:  make demo  |  make test
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
DEMO   := demo

.PHONY: install readers demo lint test test-fast soak bench fuzz clean

# torch is installed first and exactly (the CPU wheel kept on this machine); any other spec pulls a CUDA build.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev,detect,view]'
	touch $(STAMP)

install: $(STAMP)

# The readers' venv: nerfstudio's and lerobot's own readers, which the export tests load our exports with
# (tests/export/readers/). Never a piv3etl dependency: --no-deps plus what their readers import. Where it cannot
# be built (no package index), the reason is kept in $(READERS)/FAILED and those tests skip with it.
READERS := .venv-readers
READERS_STAMP := $(READERS)/.installed-stamp
$(READERS_STAMP): tests/export/readers/requirements.txt
	rm -rf $(READERS)
	{ $(PYTHON) -m venv $(READERS) \
	  && $(READERS)/bin/python -m pip install --quiet --upgrade pip \
	  && $(READERS)/bin/python -m pip install --quiet torch==2.13.0 \
	  && $(READERS)/bin/python -m pip install --quiet --no-deps nerfstudio==1.1.5 lerobot==0.4.4 \
	  && $(READERS)/bin/python -m pip install --quiet -r tests/export/readers/requirements.txt \
	  && touch $(READERS_STAMP); } 2>$(READERS).log \
	  || { mkdir -p $(READERS); echo "the readers' venv could not be built: $$(tail -n 3 $(READERS).log)" > $(READERS)/FAILED; }

readers: $(READERS_STAMP)

# The sample contains deliberately broken files, so ingest exits 3 ("some inputs failed"); any other
# non-zero exit fails the demo. Its 8 s video clips are shorter than the dataset's 25–50 s: --no-clip-limits.
demo: install
	rm -rf $(DEMO)
	$(BIN)/piv3etl sample $(DEMO)/capture --scenes 6 --seed 0
	$(BIN)/piv3etl ingest $(DEMO)/store $(DEMO)/capture --workers 2 --no-clip-limits || test $$? -eq 3
	$(BIN)/piv3etl verify $(DEMO)/store
	$(BIN)/piv3etl export $(DEMO)/store $(DEMO)/piv3cams --layout piv3cams
	$(BIN)/piv3etl stats $(DEMO)/store --workers 2
	$(BIN)/piv3etl register $(DEMO)/store --workers 2
	$(BIN)/piv3etl report $(DEMO)/store
	$(BIN)/piv3etl sql $(DEMO)/store "SELECT index, kind, round(valid_fraction, 3) AS valid, median_depth_mm, round(focal_px) AS f_px, baseline_mm FROM depth WHERE kind LIKE 'depth%' ORDER BY index, kind"
	$(BIN)/piv3etl sql $(DEMO)/store "SELECT scene, camera, round(offset_frames, 2) AS offset_frames, method, round(confidence, 2) AS confidence, status, grid_frames FROM alignment ORDER BY scene, camera"
	$(BIN)/piv3etl sql $(DEMO)/store "SELECT camera, count(*) AS images, count(*) FILTER (WHERE len(flags) > 0) AS flagged, array_to_string(list_sort(list_distinct(flatten(list(flags)))), ', ') AS flags_seen FROM images GROUP BY camera ORDER BY camera"
	$(BIN)/piv3etl sql $(DEMO)/store "SELECT media, scenes, images_analysed, instances, round(instances_per_scene, 3) AS per_scene, model FROM summary"
	$(BIN)/piv3etl sql $(DEMO)/store "SELECT media, camera_from, camera_to, count(*) AS pairs, count(*) FILTER (WHERE status = 'ok') AS ok, round(median(uncertainty_px), 3) AS median_uncertainty_px FROM registration GROUP BY ALL ORDER BY ALL"
	$(BIN)/piv3etl sql $(DEMO)/store "SELECT run_id, kind, status, json_extract(table_versions, '$$.frames') AS frames_version FROM runs ORDER BY finished_at"
	$(BIN)/piv3etl view $(DEMO)/store --set set01 --out $(DEMO)/set01.rrd
	@echo "report: $(DEMO)/store/report.html"
	@echo "see set01 in sync: $(BIN)/rerun $(DEMO)/set01.rrd   (or: piv3etl view $(DEMO)/store --set set01 --serve)"

# Style, types and layering, before the tests (.ci/run): ruff's rules and format, mypy --strict on all of piv3etl
# (pyproject.toml) and the import contracts.
lint: install
	$(BIN)/python -m ruff check .
	$(BIN)/python -m ruff format --check .
	$(BIN)/python -m mypy
	$(BIN)/lint-imports --no-cache

# Two workers (pytest-xdist), one module at a time each: the suite is ~1.3× faster on 2 cores than serially.
TEST_WORKERS ?= 2
test: install readers
	bash .ci/install-chromium
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=30

# The tests that need no flow, no server and no full ingest: the loop to run while editing.
test-fast: install
	$(BIN)/python -m pytest -q -m "not slow and not flow"

# The crash-safety tests with four times the kill points of make test (an hour or more on 2 cores).
soak: install
	PIV3ETL_CRASH_TRIALS=40 PIV3ETL_CRASH_VIDEO_TRIALS=12 PIV3ETL_CRASH_S3_TRIALS=20 \
		$(BIN)/python -m pytest -q tests/flows/test_crash_safety.py

bench: install
	$(BIN)/python bench/raw_ingest.py
	$(BIN)/python bench/video_ingest.py --repeat 3
	$(BIN)/python bench/stereo.py
	$(BIN)/python bench/stats.py
	$(BIN)/python bench/manifests.py

# Coverage-guided fuzzing of every parser we wrote (atheris), a minute each, seeded from a sample capture and the
# corpus; a crash leaves its input in fuzz-crashes/ (make it a regression test in tests/property/test_parser_fuzz.py).
FUZZ_SECONDS ?= 60
fuzz: install
	rm -rf $(VENV)/fuzz-capture && $(BIN)/piv3etl sample $(VENV)/fuzz-capture --scenes 1 --seed 3
	$(BIN)/python tests/fuzz/atheris_parsers.py all --seconds $(FUZZ_SECONDS) --capture $(VENV)/fuzz-capture

clean:
	rm -rf $(DEMO) .pytest_cache .hypothesis $(READERS) $(READERS).log
