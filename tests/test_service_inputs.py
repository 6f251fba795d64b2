"""What the service is given: source URIs (declared query keys, URL-encoding, live vs recorded), the run options'
single declaration, and the atomic writes it relies on (which never touch the process umask)."""
from __future__ import annotations

import argparse
import os
import stat
import threading

import pytest

from proxytta_edge.adapters.atomic import atomic_write_bytes, remove_stale_temps
from proxytta_edge.adapters.source import SourceError, SourceURI, is_live_uri, open_source


def test_unknown_synthetic_query_key_is_refused_with_the_known_ones():
    with pytest.raises(SourceError, match=r"synthetic:indoor\?shfit=fog: unknown query parameter\(s\) shfit "
                                          r"\(known for synthetic: .*shift.*strength"):
        open_source("synthetic:indoor?shfit=fog")
    assert open_source("synthetic:indoor?shift=fog&frames=2&size=24x32").shift == "fog"


def test_query_values_are_url_encoded_when_joined():
    uri = SourceURI.parse("synthetic:indoor?frames=2").with_query(note="a&b=c+d", path="/x y/z")
    assert uri.query == {"frames": "2", "note": "a&b=c+d", "path": "/x y/z"}
    assert SourceURI.parse(uri.raw).query == uri.query  # the round trip holds


@pytest.mark.parametrize("uri, live", [
    ("cam:0", True), ("cam:/dev/video2?fx=1", True), ("oak://", True), ("serial:///dev/ttyUSB0?model=ld06", True),
    ("cam:clip.mp4+serial:///dev/ttyUSB0?model=ld06", True), ("cam:clip.mp4", False), ("tum:/data/x", False),
    ("synthetic:indoor", False),
])
def test_live_uris_are_told_from_recorded_ones_before_anything_opens(uri, live):
    assert is_live_uri(uri) is live


def test_atomic_write_never_touches_the_umask(tmp_path, monkeypatch):
    """Files get the permissions open() gives under the process umask, without os.umask being called (setting
    it, even for a moment, races with every other thread that creates files)."""
    calls = []
    real = os.umask
    monkeypatch.setattr(os, "umask", lambda m: calls.append(m) or real(m))
    mask = real(0o027)
    real(0o027)
    try:
        errors = []

        def writer(k: int) -> None:
            try:
                for i in range(20):
                    atomic_write_bytes(tmp_path / f"f{k}-{i}.bin", b"x" * 100)
            except Exception as exc:  # collected: a thread's exception would be lost
                errors.append(exc)

        threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors and calls == []
        modes = {stat.S_IMODE(p.stat().st_mode) for p in tmp_path.glob("f*.bin")}
        assert modes == {0o640} and len(list(tmp_path.glob("f*.bin"))) == 80
        assert not list(tmp_path.glob(".*.tmp"))
    finally:
        real(mask)


def test_stale_temporary_files_of_a_dead_writer_are_removed(tmp_path):
    target = tmp_path / "state.safetensors"
    dead = tmp_path / ".state.safetensors.999999999.abcd.tmp"  # no such pid
    mine = tmp_path / f".state.safetensors.{os.getppid()}.beef.tmp"  # a live process's file stays
    other = tmp_path / ".other.bin.999999999.abcd.tmp"  # another target's file stays
    for p in (dead, mine, other):
        p.write_bytes(b"half")
    assert remove_stale_temps(target) == [dead]
    assert mine.exists() and other.exists()


def test_run_flags_and_toml_schema_come_from_one_declaration():
    from proxytta_edge.edge_runtime.run_options import BY_SECTION, OPTIONS, add_arguments, merge

    p = argparse.ArgumentParser()
    add_arguments(p, section="run")
    add_arguments(p, section="method")
    args = p.parse_args(["--state-every", "7", "--lr", "0.001", "--source", "synthetic:indoor"])
    opts = merge(args, {"run": {"state_every": 3, "threads": 2}, "guard": {"window": 9}})
    assert (opts.state_every, opts.threads, opts.source) == (7, 2, "synthetic:indoor")  # CLI over config
    assert opts.overrides == {"lr": 0.001} and opts.guard_config().window == 9
    assert opts.max_failures == 10 and opts.presets is None  # built-in defaults
    from proxytta_edge.edge_runtime.guard import GuardConfig
    import dataclasses

    assert set(BY_SECTION["guard"]) == {f.name for f in dataclasses.fields(GuardConfig)}
    assert len({(o.section, o.name) for o in OPTIONS}) == len(OPTIONS)
