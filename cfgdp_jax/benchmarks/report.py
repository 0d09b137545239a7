"""Benchmark results as files: one JSON per (machine, preset) run of `cfgdp bench`, a markdown
table of it, and the table of docs/benchmarks.md rebuilt from every recorded JSON (docs/bench/*.json).

JSON layout: {"format": 1, "machine": timing.machine_info(), "config": preset, "command": argv,
              "rows": [suite rows ...]}
A kept result (record_result) merges several runs, so each of its rows carries its own
"recorded": {"date_utc", "loadavg_1min", "command"} of the run that measured it; the header's
machine facts and command are those of the latest run.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Iterable

from cfgdp_jax.benchmarks.timing import machine_label
from cfgdp_jax.fileio import write_text_atomic

FORMAT = 1
README_BEGIN = "<!-- bench:begin (written by `cfgdp bench --record`; do not edit by hand) -->"
README_END = "<!-- bench:end -->"
ORDER = ("peak_matmul", "peak_copy", "sim", "policy", "act", "train", "rollouts")


def slug(machine: dict) -> str:
    """A file-name-safe machine name: 'nvidia-h100-80gb-hbm3', 'cpu-amd-epyc-2-cores'."""
    if machine.get("backend") == "cpu":
        s = f"cpu-{machine.get('host_cpu')}-{machine.get('host_cores')}-cores"
    else:
        s = str(machine.get("device")) + (f"-x{machine['device_count']}" if machine.get("device_count", 1) > 1 else "")
    return re.sub(r"[^a-z0-9]+", "-", s.lower()).strip("-")


def _num(v: float, unit: str) -> str:
    if unit in ("physics steps/s",) and v >= 1e6:
        return f"{v / 1e6:.2f} M {unit}"
    if unit in ("physics steps/s",) and v >= 1e3:
        return f"{v / 1e3:.0f}k {unit}"
    if unit.startswith("ms"):
        return f"{v:.2f} {unit}"
    if v >= 100:
        return f"{v:,.0f} {unit}"
    return f"{v:.3g} {unit}"


def _details(r: dict) -> str:
    b = r["bench"]
    if b in ("policy", "act"):
        d = f"p99 {r['p99_ms']:.2f} ms, {r['n']} calls, compile + first call {r.get('compile_plus_first_call_s')} s"
        if r.get("params"):
            d += f", {r['params'] / 1e6:.1f} M params"
        return d
    if b == "train":
        d = f"step p50 {r['p50_ms']:.1f} ms / p99 {r['p99_ms']:.1f} ms, {r['params'] / 1e6:.3g} M params"
        if "gflop_per_sample" in r:
            d += f", {r['gflop_per_sample']:.3g} GFLOP/sample, {r['achieved_tflops']:.3g} TFLOP/s"
        if "mfu" in r:
            d += f" = {100 * r['mfu']:.0f} % of the measured {r['compute_dtype']} matmul peak"
        if r.get("devices_used", 1) > 1:
            d += f", {r['devices_used']} devices"
        return d
    if b == "sim":
        return (f"{r['control_steps_per_s']:,.0f} control steps/s, median of {r['n']} calls, "
                f"compile + first call {r['compile_plus_first_call_s']} s")
    if b == "rollouts":
        return (f"{r['episodes']} rollouts in {r['total_s']} s (render {r['render_s']} s, physics "
                f"{r['physics_s']} s, policy {r['policy_s']} s), {r['frames']} frames, {r['success']} succeeded")
    return f"median of {r['n']}, p99 {r['p99_ms']:.3f} ms"


def recorded(result: dict) -> dict:
    """The stamp of a run's rows: when it ran, the machine's load then, its command."""
    m = result.get("machine", {})
    return {"date_utc": m.get("date_utc"), "loadavg_1min": m.get("loadavg_1min"), "command": result.get("command")}


def stamped(result: dict) -> list[dict]:
    """The result's rows, each with its "recorded" stamp (the result's own where a row has none)."""
    stamp = recorded(result)
    return [r if "recorded" in r else {**r, "recorded": stamp} for r in result["rows"]]


def rows_markdown(results: Iterable[dict], *, header: bool = True) -> str:
    """A markdown table of benchmark result files (dicts as written by `write_result`); each row's
    details end with the date it was measured on (its "recorded" stamp, else the result's)."""
    lines = ["| machine | preset | measure | number | details |", "| --- | --- | --- | --- | --- |"] if header else []
    for res in results:
        m = machine_label(res["machine"])
        rows = sorted(stamped(res), key=lambda r: (ORDER.index(r["bench"]) if r["bench"] in ORDER else 99))
        for r in rows:
            date = (r["recorded"].get("date_utc") or "")[:10]
            lines.append(f"| {m} | {r.get('config') or '-'} | {r['what']} | **{_num(r['value'], r['unit'])}** | "
                         f"{_details(r)}{f', {date}' if date else ''} |")
    return "\n".join(lines) + "\n"


def write_result(out_dir: str | os.PathLike, result: dict) -> Path:
    """Write result JSON (and a .md table beside it) atomically; returns the JSON path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"bench_{slug(result['machine'])}_{result['config']}.json"
    write_text_atomic(path, json.dumps(result, indent=1) + "\n")
    write_text_atomic(path.with_suffix(".md"), rows_markdown([result]))
    return path


def record_result(kept_dir: str | os.PathLike, result: dict) -> Path:
    """Merge `result` into the kept result of the same machine and preset in `kept_dir`: its
    rows replace the kept rows with the same (bench, what), the other kept rows stay (so a
    `--only sim` run does not drop the policy rows); the machine facts become the new ones,
    and every row keeps the "recorded" stamp of the run that measured it (`stamped`).
    A kept file that is not a result is refused (ValueError naming it), never overwritten."""
    kept = Path(kept_dir)
    path = kept / f"bench_{slug(result['machine'])}_{result['config']}.json"
    rows = stamped(result)
    if path.exists():
        (old,) = load_results([path])
        new_ids = {(r["bench"], r["what"]) for r in rows}
        rows = [r for r in stamped(old) if (r["bench"], r["what"]) not in new_ids] + rows
    return write_result(kept, {**result, "rows": rows})


def load_results(paths: Iterable[str | os.PathLike]) -> list[dict]:
    out = []
    for p in paths:
        try:
            res = json.loads(Path(p).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{p}: not a benchmark result ({e})") from e
        if not isinstance(res, dict) or res.get("format") != FORMAT or "rows" not in res or "machine" not in res:
            raise ValueError(f"{p}: not a cfgdp bench result (format {FORMAT} with 'machine' and 'rows')")
        out.append(res)
    return sorted(out, key=lambda r: (r["machine"].get("backend") == "cpu", machine_label(r["machine"]), r["config"]))


def update_readme(readme: str | os.PathLike, results: list[dict]) -> None:
    """Replace the README's block between README_BEGIN and README_END with the table of
    `results`; refuses (ValueError naming the file) when the markers are missing."""
    path = Path(readme)
    text = path.read_text()
    i, j = text.find(README_BEGIN), text.find(README_END)
    if i < 0 or j < i:
        raise ValueError(f"{path}: no benchmark block ({README_BEGIN!r} ... {README_END!r})")
    block = f"{README_BEGIN}\n{rows_markdown(results)}{README_END}"
    write_text_atomic(path, text[:i] + block + text[j + len(README_END):])
