"""CPU feature flags and the bf16 decision: native bf16 matmul hardware or not."""
import pytest

from model.nn.ops import cpu_features


def _cpuinfo(tmp_path, flags):
    p = tmp_path / "cpuinfo"
    block = f"processor\t: {{i}}\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse2 {flags}\n\n"
    p.write_text(block.format(i=0) + block.format(i=1))
    return str(p)


def test_cpu_info_reads_the_model_name_and_flags(tmp_path):
    name, flags = cpu_features.cpu_info(_cpuinfo(tmp_path, "avx2 fma"))
    assert name == "Test CPU 9000" and {"avx2", "fma", "sse2"} <= flags and "avx512_bf16" not in flags
    assert cpu_features.cpu_info(str(tmp_path / "absent")) == ("", frozenset())


@pytest.mark.parametrize("flags, native", [("avx2 fma", False), ("avx2 avx512f avx512_bf16", True),
                                           ("avx2 amx_tile amx_bf16", True)])
def test_bf16_is_used_only_with_bf16_hardware(tmp_path, monkeypatch, flags, native):
    info = cpu_features.cpu_info(_cpuinfo(tmp_path, flags))
    monkeypatch.setattr(cpu_features, "cpu_info", lambda: info)
    cpu_features.native_bf16_matmul.cache_clear()
    try:
        assert cpu_features.native_bf16_matmul() is native
        note = cpu_features.bf16_fallback_note("cpu")
        assert (note is None) is native
        if not native:  # one line naming the CPU and what happens instead
            assert "Test CPU 9000" in note and "float32" in note and "\n" not in note
        assert cpu_features.bf16_fallback_note("cuda:0") is None  # GPUs decide for themselves
    finally:
        cpu_features.native_bf16_matmul.cache_clear()


def test_without_flags_a_timed_probe_decides(monkeypatch):
    assert isinstance(cpu_features._probe_bf16_faster(seconds=0.001), bool)
    monkeypatch.setattr(cpu_features, "cpu_info", lambda: ("", frozenset()))
    monkeypatch.setattr(cpu_features, "_probe_bf16_faster", lambda: True)
    cpu_features.native_bf16_matmul.cache_clear()
    try:
        assert cpu_features.native_bf16_matmul() is True
    finally:
        cpu_features.native_bf16_matmul.cache_clear()
