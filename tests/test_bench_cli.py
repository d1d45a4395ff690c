"""`dea-twin bench`: what it leaves behind."""
import pytest


def test_bench_c_kernel_leaves_no_temporary_folder(tmp_path, monkeypatch):
    import tempfile

    from dea_twin.bench import build_c_kernel
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    lib = build_c_kernel()
    if lib is None:
        pytest.skip("no C compiler")
    assert callable(lib.run_sine)          # still loaded after its file is gone
    assert list(tmp_path.iterdir()) == []
