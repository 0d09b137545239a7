"""The benchmark suite's plumbing (timing statistics, result files, the README table, the CLI).
No timing is asserted: speeds are benchmarks (`make bench`), never test conditions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cfgdp_jax import cli
from cfgdp_jax.benchmarks import report, timing

MACHINE = {"backend": "gpu", "device": "NVIDIA H100 80GB HBM3", "device_count": 1, "host_cpu": "x", "host_cores": 16}


def test_summarize_ms_matches_numpy():
    s = np.random.default_rng(0).exponential(0.01, 501)
    out = timing.summarize_ms(s)
    assert out["n"] == 501
    assert out["p50_ms"] == pytest.approx(np.median(s) * 1e3, rel=1e-4)
    assert out["p99_ms"] == pytest.approx(np.percentile(s, 99) * 1e3, rel=1e-4)
    assert out["min_ms"] <= out["p50_ms"] <= out["p99_ms"] <= out["max_ms"]
    with pytest.raises(ValueError, match="no timings"):
        timing.summarize_ms([])


def test_time_calls_times_only_the_repeats():
    calls, synced = [], []
    first, t = timing.time_calls(lambda i: calls.append(i) or i, warmup=2, repeats=5, sync=synced.append)
    assert calls == list(range(8)) and synced == calls  # first, 2 warm-up, 5 timed; each synced
    assert t["n"] == 5 and first >= 0
    with pytest.raises(ValueError, match="repeats"):
        timing.time_calls(lambda i: i, warmup=0, repeats=0)


def _result(rows, machine=MACHINE, config="paper"):
    return {"format": report.FORMAT, "machine": machine, "config": config, "command": ["cfgdp", "bench"], "rows": rows}


def test_markdown_and_files(tmp_path):
    rows = [{"bench": "train", "what": "cfgdp train step, batch 64, bfloat16", "config": "paper", "value": 3000.0,
             "unit": "samples/s", "p50_ms": 21.3, "p99_ms": 22.0, "n": 30, "params": 333e6, "compute_dtype": "bfloat16",
             "gflop_per_sample": 40.0, "achieved_tflops": 120.0, "mfu": 0.2},
            {"bench": "peak_matmul", "what": "8192 matmul", "config": None, "value": 600.0, "unit": "TFLOP/s",
             "p50_ms": 1.8, "p99_ms": 1.9, "n": 20, "dtype": "bfloat16"}]
    md = report.rows_markdown([_result(rows)])
    lines = md.strip().splitlines()
    assert len(lines) == 4 and lines[2].startswith("| NVIDIA H100 80GB HBM3 | - | 8192 matmul")  # peaks first
    assert "**3,000 samples/s**" in lines[3] and "20 % of the measured bfloat16 matmul peak" in lines[3]
    path = report.write_result(tmp_path, _result(rows))
    assert path.name == "bench_nvidia-h100-80gb-hbm3_paper.json"
    assert json.loads(path.read_text())["rows"] == rows and path.with_suffix(".md").read_text() == md
    bad = tmp_path / "bench_bad.json"
    bad.write_text('{"rows": []}')
    with pytest.raises(ValueError, match="bench_bad.json"):
        report.load_results([bad])


def test_readme_block_is_replaced_and_the_rest_kept(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\nbefore\n{report.README_BEGIN}\nold table\n{report.README_END}\nafter\n")
    cpu = {**MACHINE, "backend": "cpu", "device": "AMD", "host_cpu": "AMD EPYC", "host_cores": 2}
    res = [_result([{"bench": "sim", "what": "256 envs", "config": "cpu", "value": 96000.0, "unit": "physics steps/s",
                     "control_steps_per_s": 9600.0, "n": 5, "compile_plus_first_call_s": 7.6}], machine=cpu, config="cpu")]
    report.update_readme(readme, res)
    text = readme.read_text()
    assert text.startswith("# title\nbefore\n") and text.endswith(f"{report.README_END}\nafter\n")
    assert "old table" not in text and "| CPU 2 cores (AMD EPYC) | cpu | 256 envs | **96k physics steps/s** |" in text
    plain = tmp_path / "PLAIN.md"
    plain.write_text("no markers\n")
    with pytest.raises(ValueError, match="PLAIN.md"):
        report.update_readme(plain, res)
    assert plain.read_text() == "no markers\n"


def test_make_bench_rebuilds_the_table_of_docs_benchmarks_and_it_is_current(tmp_path):
    # the file `make bench` passes to --readme holds the block, and the committed table is the one
    # update_readme writes from the kept results in docs/bench/
    root = Path(__file__).resolve().parents[1]
    (line,) = [ln for ln in (root / "Makefile").read_text().splitlines() if "--record docs/bench" in ln]
    target = line.split("--readme", 1)[1].split()[0]
    assert target == "docs/benchmarks.md"
    doc = root / target
    copy = tmp_path / "benchmarks.md"
    copy.write_text(doc.read_text())
    report.update_readme(copy, report.load_results(sorted((root / "docs" / "bench").glob("bench_*.json"))))
    assert copy.read_text() == doc.read_text()
    assert "| CPU 2 cores (AMD EPYC) | cpu | cfgdp: DDIM-10 + CFG, batch 1" in doc.read_text()


def test_bench_cli_refuses_bad_arguments(capsys):
    assert cli.main(["bench", "--config", "tiny", "--only", "policy,nope"]) == 2
    assert "--only" in capsys.readouterr().err
    assert cli.main(["bench", "--config", "tiny", "--dtypes", "float16"]) == 2
    assert "--dtypes" in capsys.readouterr().err
    assert cli.main(["bench", "--config", "tiny", "--readme", "README.md"]) == 2
    assert "--record" in capsys.readouterr().err
    assert cli.main(["bench", "--config", "tiny", "policy.sampler_unroll=0"]) == 2
    assert "sampler_unroll" in capsys.readouterr().err


def test_bench_cli_runs_records_and_rebuilds_the_readme(tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_text(f"x\n{report.README_BEGIN}\n{report.README_END}\n")
    rc = cli.main(["bench", "--config", "tiny", "--only", "policy", "--calls", "3", "--out", str(tmp_path / "out"),
                   "--record", str(tmp_path / "kept"), "--readme", str(readme)])
    assert rc == 0
    kept = list((tmp_path / "kept").glob("bench_*_tiny.json"))
    assert len(kept) == 1
    res = json.loads(kept[0].read_text())
    (row,) = res["rows"]
    assert row["bench"] == "policy" and row["n"] == 3 and row["compute_dtype"] == "float32"
    assert 0 < row["min_ms"] <= row["p50_ms"] <= row["p99_ms"] and row["params"] > 0
    assert res["machine"]["backend"] == "cpu" and res["machine"]["jax"]
    assert "cfgdp: DDIM-10 + CFG, batch 1, float32, host -> host" in readme.read_text()
    capsys.readouterr()


def test_recording_merges_rows_by_what_was_measured(tmp_path):
    def row(bench, what, value):
        return {"bench": bench, "what": what, "config": "paper", "value": value, "unit": "ms p50",
                "p50_ms": value, "p99_ms": value, "n": 3, "compile_plus_first_call_s": 1.0}

    def on(date, load):
        return {**MACHINE, "date_utc": date, "loadavg_1min": load}

    report.record_result(tmp_path, _result([row("policy", "fp32", 12.0), row("policy", "bf16", 6.0),
                                            row("act", "act", 1.0)], machine=on("2026-12-15 00:03", 0.5)))
    path = report.record_result(tmp_path, {**_result([row("policy", "bf16", 4.0), row("policy", "bf16 [unroll]", 3.0)],
                                                     machine=on("2026-12-18 05:32", 0.6)),
                                           "command": ["cfgdp", "bench", "--only", "policy"]})
    kept = json.loads(path.read_text())
    rows = {r["what"]: r["value"] for r in kept["rows"]}
    assert rows == {"fp32": 12.0, "act": 1.0, "bf16": 4.0, "bf16 [unroll]": 3.0}
    # each row keeps when and how it was measured; the header is the latest run's
    when = {r["what"]: (r["recorded"]["date_utc"], r["recorded"]["loadavg_1min"], r["recorded"]["command"][-1])
            for r in kept["rows"]}
    assert when == {"fp32": ("2026-12-15 00:03", 0.5, "bench"), "act": ("2026-12-15 00:03", 0.5, "bench"),
                    "bf16": ("2026-12-18 05:32", 0.6, "policy"), "bf16 [unroll]": ("2026-12-18 05:32", 0.6, "policy")}
    assert kept["machine"]["date_utc"] == "2026-12-18 05:32"
    md = {line.split(" | ")[2]: line for line in report.rows_markdown([kept]).splitlines()[2:]}
    assert md["fp32"].endswith(", 2026-12-15 |") and md["bf16"].endswith(", 2026-12-18 |")
    # a third run leaves the stamps of the rows it does not measure alone
    path = report.record_result(tmp_path, _result([row("act", "act", 2.0)], machine=on("2026-12-19 10:00", 0.1)))
    kept = {r["what"]: r["recorded"]["date_utc"] for r in json.loads(path.read_text())["rows"]}
    assert kept == {"fp32": "2026-12-15 00:03", "bf16": "2026-12-18 05:32", "bf16 [unroll]": "2026-12-18 05:32",
                    "act": "2026-12-19 10:00"}
    path.write_text("{}")  # a kept file that is not a result is refused, not overwritten
    with pytest.raises(ValueError, match=path.name):
        report.record_result(tmp_path, _result([row("act", "act", 2.0)]))
    assert path.read_text() == "{}"
