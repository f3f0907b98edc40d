"""bench/common's CPU description and bench/readme_table's per-CPU-class sections."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import common  # noqa: E402
import readme_table  # noqa: E402

AMD = """processor\t: 0
model name\t: AMD EPYC 7B13
flags\t\t: fpu sse2 avx fma avx2 bmi2
"""
XEON = """processor\t: 0
model name\t: Intel(R) Xeon(R) Platinum 8481C
flags\t\t: fpu avx2 fma avx512f avx512_bf16 amx_bf16 amx_tile
processor\t: 1
model name\t: ignored
"""


def test_cpu_description_and_class():
    amd, xeon = common.cpu_description(AMD), common.cpu_description(XEON)
    assert amd == {"cpu": "AMD EPYC 7B13", "cpu_features": ["avx2", "fma"]}
    assert xeon["cpu"] == "Intel(R) Xeon(R) Platinum 8481C"
    assert common.cpu_class(amd) == "AMD EPYC 7B13 (AVX2, no AVX-512, no native bf16)"
    assert common.cpu_class(xeon).endswith("(AVX-512, native bf16, AMX)")
    assert common.cpu_class({"cpus": 2}) == "CPU not recorded"


def _result(folder: Path, name: str, cpu: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(json.dumps({
        "date": "2026-12-18", "machine": {"cpus": 2, "platform": "Linux", **cpu},
        "rows": [{"name": "decode rate", "value": 12.5, "unit": "tok/s", "target": 10.0}]}))


def test_table_shows_each_cpu_class_under_its_own_heading(tmp_path):
    results = tmp_path / "results"
    _result(results, "bench.json", common.cpu_description(XEON))
    _result(results / "amd-epyc-avx2", "bench.json", common.cpu_description(AMD))
    (results / "empty").mkdir()
    text = readme_table.table(results)
    head, sub = text.split("#### Another CPU class: `amd-epyc-avx2/`")
    assert "`bench.json`" in head and "native bf16, AMX" in head
    assert "`amd-epyc-avx2/bench.json`" in sub and "no native bf16" in sub
    assert "| decode rate | 12.50 | tok/s | >= 10 (met) |" in sub
    assert "empty" not in text
