# AR Scene Author — the README's two commands are `make demo` and `make test`.
PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
VPY := $(VENV)/bin/python
VERSION := $(shell sed -n 's/^version = "\(.*\)"/\1/p' blender_manifest.toml)
PLATFORM := $(shell $(PY) -c "import platform as p; s={'Linux':'linux','Windows':'windows','Darwin':'macos'}[p.system()]; a='arm64' if p.machine().lower() in ('arm64','aarch64') else 'x64'; print(f'{s}_{a}')")
ZIP := dist/ar_scene_author-$(VERSION)-$(PLATFORM).zip
SOURCES := $(shell find __init__.py blender_manifest.toml addon operators panels core blend_assets -type f -not -path '*/__pycache__/*' 2>/dev/null)

.PHONY: venv dist dist-all demo test test-core bench-clips bench-tracking bench-memory bench-planes bench-gallery bench-occlusion bench-occlusion-raycast bench-sidecars bench-drift bench-densify clean

venv: $(VENV)/.stamp
$(VENV)/.stamp: requirements.lock
	@$(PY) -c "import sys; assert sys.version_info[:2] == (3, 11), 'Python 3.11 is needed (bpy 5.0 wheels are cp311)'" 
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q -r requirements.lock
	touch $@

dist: $(ZIP)
$(ZIP): $(VENV)/.stamp $(SOURCES) tools/build_extension.py
	$(VPY) tools/build_extension.py --out dist

dist-all: $(VENV)/.stamp
	$(VPY) tools/build_extension.py --all --out dist

demo: $(ZIP)
	rm -rf out/demo/blender_user
	AR_SCENE_USER_DIR=$(CURDIR)/out/demo/blender_user AR_SCENE_ZIP=$(CURDIR)/$(ZIP) ./ar-scene demo --out out/demo

test: $(ZIP)
	AR_SCENE_ZIP=$(CURDIR)/$(ZIP) $(VPY) -m pytest tests -q -p no:cacheprovider

test-core: $(VENV)/.stamp
	$(VPY) -m pytest tests/core -q

bench-clips: $(VENV)/.stamp
	$(VPY) bench/clips.py

bench-tracking: $(VENV)/.stamp
	$(VPY) bench/tracking.py

bench-memory: $(VENV)/.stamp
	$(VPY) bench/tracking_memory.py

bench-planes: $(VENV)/.stamp
	$(VPY) bench/planes.py

bench-gallery: $(VENV)/.stamp
	$(VPY) bench/gallery.py

bench-occlusion: $(VENV)/.stamp
	$(VPY) bench/occlusion.py

bench-occlusion-raycast: $(VENV)/.stamp
	$(VPY) bench/occlusion_raycast.py

bench-sidecars: $(VENV)/.stamp
	$(VPY) bench/sidecars.py

bench-drift: $(VENV)/.stamp
	$(VPY) bench/track_drift.py

bench-densify: $(VENV)/.stamp
	$(VPY) bench/densify.py

clean:
	rm -rf build dist out .blender_user
