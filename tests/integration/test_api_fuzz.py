"""schemathesis against the API's own OpenAPI document (bench/api_fuzz.py: the real app on
uvicorn, a real router, the real mapper and source services, a stand-in fusion): no server error,
no answer that breaks its schema, no undocumented status, content type or header, bodies the
schema refuses are refused, auth is enforced. Bounded (about half a minute on two cores); the
script runs longer ones: ``.venv/bin/python bench/api_fuzz.py --max-examples 500``."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("schemathesis")

from tests import bench_scripts  # noqa: E402

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "api_fuzz.py"
MAX_EXAMPLES = 200

# Failures this test accepts, each in a route this suite's API owner does not write, with why.
# An entry that no longer fails is reported below so that it is removed.
KNOWN: dict[tuple[str, str], str] = {}


def load_script():
    return bench_scripts.load_script(SCRIPT, "api_fuzz")


@pytest.mark.slow
def test_schemathesis_finds_nothing(tmp_path):
    fuzz = load_script()
    result = fuzz.run(max_examples=MAX_EXAMPLES, seed=1, keep=tmp_path / "fuzz", verbose=False)
    failures = {(f["code"], op): f["title"] for f in result["failures"] for op in f.get("operations", ["?"])}
    print(f"\nschemathesis: {result['cases']} cases ({result['requests']} requests) over {result['operations']} "
          f"operations in {result['seconds']} s; statuses {dict(sorted(result['statuses'].items()))}")
    for key, why in KNOWN.items():
        print(f"  known: {key} ({why})" + ("" if key in failures else ": no longer fails, remove it from KNOWN"))
    unexpected = {k: v for k, v in failures.items() if k not in KNOWN}
    assert not unexpected, f"{unexpected}\n{result['output'][-8000:]}"
    assert result["operations"] >= 14 and result["cases"] >= 500, result["output"][-3000:]
    statuses = result["statuses"]
    assert not any(s.startswith("5") for s in statuses), statuses
    expected = ["200", "202", "204", "400", "401", "404", "405", "409", "422"]
    for status in expected:
        assert statuses.get(status), (status, statuses)              # the run reached every kind of answer
