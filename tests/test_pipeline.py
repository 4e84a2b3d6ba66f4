"""The cache keys of ``sagtwin run`` (make run): every source a stage depends on exists."""

from __future__ import annotations

from sagtwin_ros import pipeline


def test_every_stage_source_exists_and_is_read():
    for stage, names in pipeline.STAGE_SOURCES.items():
        for name in names:
            assert (pipeline._PKG / name).exists(), f"{stage}: {name} is not in the package"
        code = pipeline._sources(stage)
        assert len(code) >= len(names) and all(code), stage


def test_a_stage_key_changes_with_its_code(tmp_path, monkeypatch):
    before = pipeline._digest([b"cfg", *pipeline._sources("calibrate")])
    fake = tmp_path / "pkg"
    for name in pipeline.STAGE_SOURCES["calibrate"]:
        src = pipeline._PKG / name
        for f in sorted(src.rglob("*.py")) if src.is_dir() else [src]:
            dest = fake / f.relative_to(pipeline._PKG)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(f.read_bytes())
    monkeypatch.setattr(pipeline, "_PKG", fake)
    assert pipeline._digest([b"cfg", *pipeline._sources("calibrate")]) == before
    (fake / "detector" / "base.py").write_bytes(b"# changed\n")
    assert pipeline._digest([b"cfg", *pipeline._sources("calibrate")]) != before
