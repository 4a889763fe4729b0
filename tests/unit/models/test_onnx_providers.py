"""onnxruntime's execution providers as a setting: the CPU by default, any provider named by
FUSEMAP_DETECTOR2D_PROVIDERS, checked for form when the settings are read and for availability
when the 2D worker starts (a preferred one missing falls back to the next with a log line, none
able to run stops the worker), and used by every session the worker's model opens."""

from __future__ import annotations

import logging

import pytest

from fusemap.models import WEIGHTS_DIR
from fusemap.models import onnx_runtime as ort_
from fusemap.models.onnx_runtime import CPU, ProviderError, check_providers, load_session, parse_providers
from fusemap.runtime.settings import Detector2DSettings, SettingsError, load

MODEL = WEIGHTS_DIR / "instance2d.onnx"


@pytest.fixture(autouse=True)
def restore_default():
    before = ort_.default_providers()
    yield
    ort_._default_providers = before


def test_the_setting_defaults_to_the_cpu_and_reads_a_list(monkeypatch):
    monkeypatch.delenv("FUSEMAP_DETECTOR2D_PROVIDERS", raising=False)
    assert load(Detector2DSettings).providers() == [CPU]
    monkeypatch.setenv("FUSEMAP_DETECTOR2D_PROVIDERS", " CUDAExecutionProvider , CPUExecutionProvider")
    s = load(Detector2DSettings)
    assert s.providers() == ["CUDAExecutionProvider", CPU]
    assert s.detector2d_providers == "CUDAExecutionProvider,CPUExecutionProvider"


@pytest.mark.parametrize("bad", ["", " , ", "cuda", "CUDAExecutionProvider;CPU", "CPUExecutionProvider,CPUExecutionProvider"])
def test_a_malformed_provider_list_is_refused_naming_the_variable(monkeypatch, bad):
    monkeypatch.setenv("FUSEMAP_DETECTOR2D_PROVIDERS", bad)
    with pytest.raises(SettingsError, match="FUSEMAP_DETECTOR2D_PROVIDERS"):
        load(Detector2DSettings)


def test_sessions_run_on_the_cpu_by_default_and_on_the_providers_given():
    assert ort_.default_providers() == (CPU,)
    assert load_session(MODEL).get_providers() == [CPU]
    assert load_session(MODEL, providers=[CPU]).get_providers() == [CPU]
    assert load_session(MODEL, providers="CPUExecutionProvider").get_providers() == [CPU]


def test_a_preferred_provider_this_onnxruntime_lacks_falls_back_to_the_next_with_a_log_line(caplog):
    import onnxruntime as ort

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has CUDA")
    with caplog.at_level(logging.WARNING, logger="fusemap.models"):
        session = load_session(MODEL, providers="CUDAExecutionProvider,CPUExecutionProvider")
    assert session.get_providers() == [CPU]
    [line] = [r for r in caplog.records if r.name == "fusemap.models"]
    assert "CUDAExecutionProvider not available" in line.getMessage() and "onnxruntime-gpu" in line.getMessage()
    assert line.getMessage().endswith("running on CPUExecutionProvider")
    assert line.fields == {"event": "provider_fallback", "preferred": ["CUDAExecutionProvider"], "running": CPU}
    assert ort_.set_default_providers(["CUDAExecutionProvider", CPU]) == (CPU,)
    assert load_session(MODEL).get_providers() == [CPU]
    # check_providers stays strict: every one named must be there
    with pytest.raises(ProviderError, match="CUDAExecutionProvider not available.*onnxruntime-gpu"):
        check_providers("CUDAExecutionProvider,CPUExecutionProvider")


def test_with_none_of_the_named_providers_able_to_run_they_are_refused():
    import onnxruntime as ort

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has CUDA")
    with pytest.raises(ProviderError, match="CUDAExecutionProvider not available.*onnxruntime-gpu"):
        load_session(MODEL, providers=["CUDAExecutionProvider"])
    with pytest.raises(ProviderError, match="not available"):
        ort_.set_default_providers(["CUDAExecutionProvider", "TensorrtExecutionProvider"])
    assert ort_.default_providers() == (CPU,)            # unchanged by the refusal


def test_the_process_default_reaches_sessions_opened_without_providers(monkeypatch):
    seen = []
    import onnxruntime as ort

    real = ort.InferenceSession

    def spy(path, opts, providers):
        seen.append(list(providers))
        return real(path, opts, providers=providers)

    monkeypatch.setattr(ort, "InferenceSession", spy)
    assert ort_.set_default_providers(" CPUExecutionProvider ") == (CPU,)
    load_session(MODEL)
    assert seen == [[CPU]]
    assert parse_providers(["A1ExecutionProvider", "", "CPUExecutionProvider"]) == ("A1ExecutionProvider", CPU)


def test_the_2d_worker_stops_at_start_when_none_of_its_providers_can_run():
    import onnxruntime as ort
    from services.detector2d.main import Detector2DService

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has CUDA")
    s = load(Detector2DSettings, detector2d_providers="CUDAExecutionProvider")
    with pytest.raises(SettingsError, match=r"FUSEMAP_DETECTOR2D_PROVIDERS='CUDAExecutionProvider'.*"
                                            r"not available"):
        Detector2DService(s)                          # before it loads a model or opens a session
