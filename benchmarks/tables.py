"""The result tables of benchmarks/README.md, written from benchmarks/results/*.json.

    python benchmarks/tables.py           # rewrites every table between <!-- table NAME --> and <!-- /table -->
    python benchmarks/tables.py --check   # exits 1 naming the tables that differ from their JSON

Each table names the JSON files it was made from and the machine they record; the prose around it is written by hand.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

HERE = Path(__file__).parent
README = HERE / "README.md"
MARKED = re.compile(r"(<!-- table (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.DOTALL)


def ms(value: float) -> str:
    return f"{value:,.1f} ms" if value < 100 else f"{value:,.0f} ms"


def seconds(value: float) -> str:
    return f"{value:.1f} s"


def ratio(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def count(value: float) -> str:
    return f"{value:,.0f}" if value >= 100 else f"{value:.1f}"


def percent(value: float) -> str:
    return f"{100 * value:.0f} %"


def each(make_row):
    return lambda records: [make_row(r) for r in records]


def _over_the_chip(message: str) -> str:
    """libtpu's RESOURCE_EXHAUSTED in short: what the temporaries need against the HBM it has."""
    found = re.search(r"HLO temporaries \(([\d.]+)G\) exceeds available HBM \(([\d.]+)G\)", message)
    return f"temporaries {found[1]} GiB > {found[2]} GiB (compiler)" if found else "over the chip (compiler)"


def _plan_program(r: dict) -> str:
    """The config with any variant but bf16 (the compute column shows it), and the program."""
    name, _, variant = r["config"].partition(":")
    shown = f"{name} ({variant})" if variant and variant != "bf16" else name
    return shown + (" train step" if r.get("program") == "train_step" else " forward")


def _plan_cells(r: dict) -> list[str]:
    if "error" in r:
        return ["-"] * 13 + [f"does not compile: {r['error']}"]
    kernel = {"xla": "XLA"}.get(r["attention"], r["attention"])
    if r["attention"] == "default":  # named by the kernel found in the compiled program
        calls = " ".join(r["fused_calls"])
        kernel = "unset: " + ("cudnn" if "fmha" in calls else "splash" if "splash" in calls else "XLA")
    if r["fused_calls"]:
        kernel += " (in the program)"
    memory = f"{r['total_gib']:,.1f} GiB" if r["total_gib"] is not None else _over_the_chip(r["compiler_message"])
    largest = ("none" if r["largest_batch"] is None else str(r["largest_batch"])) if r["searched"] else "-"
    remat = {None: "-", "default": "auto (full)"}.get(r.get("remat"), r.get("remat"))
    return [str(r["batch"]), r["dtype"], kernel, remat, memory, f"{r['usable_gib']:.1f} GiB", "yes" if r["fits"] else "**no**",
            largest, "-" if r["tflop_per_step"] is None else f"{r['tflop_per_step']:,.1f}",
            *(["-", "-"] if not (r["estimated_s"] or 0) > 0 else  # libtpu's negative times are no estimate
              [ms(1000 * r["estimated_s"]), "-" if r["mfu_bound"] is None else percent(r["mfu_bound"])]),
            *(["-", "-"] if r.get("roofline_s") is None else  # rows recorded before the planner's roofline
              [ms(1000 * r["roofline_s"]), "-" if r["roofline_mfu"] is None else percent(r["roofline_mfu"])]),
            seconds(r["compile_s"])]


def _roofline_rows(records: list[dict]) -> list[list]:
    """Today's defaults (nothing overridden but the scanned layout or the rematerialisation) with every kernel
    costed: the estimate, the MFU of the model's FLOPs and the breakdown's shares."""
    rows = []
    for r in records:
        if " default" not in r["case"] or r.get("model_tflop_per_step") is None:  # kernel unset, nothing forced
            continue
        total, model = r["tflop_per_step"], r["model_tflop_per_step"]
        if r["roofline_s"] is None:  # over the TPU's memory: the compiler gave no program to estimate
            estimate = ["-"] * 8
        else:
            shares = [("< 1 %" if 0 < part < r["roofline_s"] / 200 else percent(part / r["roofline_s"]))
                      for part in r["breakdown_s"].values()]
            estimate = [ms(1000 * r["roofline_s"]), f"**{percent(r['roofline_mfu'])}**", *shares]
        libtpu = ms(1000 * r["estimated_s"]) if (r["estimated_s"] or 0) > 0 else "-"
        remat = {None: "-", "default": "auto (full)"}.get(r["remat"], r["remat"])
        rows.append([_plan_program(r) + (" (scanned)" if r["case"].endswith(" scan") else ""), r["target"],
                     str(r["batch"]), remat, f"{r['total_gib']:,.1f} GiB" if r["total_gib"] is not None else
                     _over_the_chip(r["compiler_message"]), "yes" if r["fits"] else "**no**", f"{total:,.1f}",
                     f"{model:,.1f}", percent(1 - model / total), *estimate, libtpu])
    return rows


# name -> (result files, headers, rows from the records); files are read in order and their records concatenated.
TABLES = {
    "attention-vs-torch": (["attention_vs_torch"], [
        "tokens", "JAX implementation", "JAX", "PyTorch SDPA", "JAX / PyTorch speed", "XLA temporaries"],
        each(lambda r: [f"{r['tokens']:,}", r["implementation"], ms(r["ms"]), ms(r["torch_sdpa_ms"]),
                   ratio(r["jax_speedup"]), f"{r['xla_temp_gib']:.2f} GiB"])),
    "block-ops-vs-torch": (["block_ops_vs_torch"], ["operation", "JAX", "PyTorch", "JAX / PyTorch speed"],
                           each(lambda r: [r["op"], ms(r["jax_ms"]),
                                           "-" if r["torch_ms"] is None else ms(r["torch_ms"]),
                                           ratio(r["jax_speedup"])])),
    "backbone-vs-reference": (["backbone_vs_reference_default"], [
        "frames", "JAX compile", "JAX", "PyTorch", "JAX / PyTorch speed", "XLA temporaries",
        "peak memory growth JAX / PyTorch", "max abs difference"],
        each(lambda r: [r["frames"], seconds(r["jax_compile_s"]), seconds(r["jax_s"]), seconds(r["torch_s"]),
                   f"**{r['jax_speedup']:.2f}**", f"{r['jax_xla_temp_gib']:.2f} GiB",
                   f"{r['jax_peak_growth_gib']:.2f} / {r['torch_peak_growth_gib']:.2f} GiB",
                   f"{r['max_abs_diff']:.1e} (outputs up to {r['max_abs_output']:.1f})"])),
    "backbone": (["backbone_tiny_70x98_s3_b2_default", "backbone_tiny_392x518_s5_b1_default",
                  "backbone_base_196x252_s2_b1_default"], [
        "preset", "params", "input (B x S x HxW)", "compile", "latency (median)", "frames/s", "XLA GFLOP"],
        each(lambda r: [r["size"], f"{r['params_M']:.2f} M" if r["params_M"] < 10 else f"{r['params_M']:.0f} M",
                   f"{r['batch']} x {r['frames']} x {r['resolution']}", seconds(r["compile_s"]),
                   ms(r["latency_ms"]), count(r["frames_per_s"]), f"{r['gflop']:.3g}"])),
    "descriptor": (["descriptor_tiny_392x518_s1_b4", "descriptor_tiny_392x518_s5_b1"], [
        "input (B x S)", "compile", "latency (median)", "images/s", "sequences/s"],
        each(lambda r: [f"{r['batch']} x {r['frames']}", seconds(r["compile_s"]), ms(r["latency_ms"]),
                   count(r["images_per_s"]), count(r["sequences_per_s"])])),
    "resize-fidelity": (["resize_fidelity_392x518"], [
        "resizer", "max abs", "mean abs", "exact values", "time per image"],
        each(lambda r: [f"`{r['resizer']}`", r["max_abs_levels"], f"{r['mean_abs_levels']:.2f}",
                   percent(r["exact_fraction"]), ms(r["ms_per_image"])])),
    "input-pipeline": (["input_pipeline"], ["source", "decoding worker processes", "images/s"],
                       each(lambda r: [r["source"], r["workers"], count(r["images_per_s"])])),
    "worker-soak": (["worker_soak"], ["source", "iterations", "resumed exactly", "hung", "seconds per iteration"],
                    each(lambda r: [r["source"], r["iterations"], r["resumed_exactly"], r["hung"],
                                    f"{r['seconds_per_iteration']:.1f} s"])),
    "inference-devices": (["inference_devices_small_112x140"], [
        "devices", "rows per device", "compilations", "first pass (with compile)", "steady pass", "images/s"],
        each(lambda r: [r["devices"], r["per_device_batch"], r["compiles"], seconds(r["first_pass_s"]),
                   f"{r['steady_pass_s']:.2f} s", count(r["images_per_s"])])),
    "inference-frame-cache": (["inference_frame_cache_small_112x140"], [
        "frame cache", "windows", "frames in the windows", "DINOv2 passes", "seconds", "R@1", "R@5"],
        each(lambda r: ["on" if r["frame_cache"] else "off", r["windows"], r["frames_in_windows"], r["dino_passes"],
                   f"{r['seconds']:.1f}", f"{r['R@1']:.1f}", f"{r['R@5']:.1f}"])),
    "search": (["search_d256_float16", "search_d1024_float16", "search_d1024_float16_chunk16384"], [
        "method", "database rows", "dim", "database size", "queries", "queries/s", "peak memory"],
        each(lambda r: [{"jax": f"JAX, chunks of {r['chunk_rows']:,}", "numpy": "numpy, full matrix"}[r["method"]],
                        f"{r['database']:,}",
                   f"{r['dim']:,}", f"{r['database_GB'] * 1e3:,.0f} MB", r["queries"], count(r["queries_per_s"]),
                   f"{r['peak_rss_GB']:.2f} GB"])),
    "search-queries": (["search_d256_float32_q250-1000-4000-16000"], [
        "method", "database rows", "queries", "k", "seconds", "queries/s", "JAX time / this", "peak memory"],
        each(lambda r: [{"jax": "JAX", "faiss": "faiss", "numpy": "numpy, full matrix"}[r["method"]],
                        f"{r['database']:,}", f"{r['queries']:,}", r["k"], f"{r['seconds']:.2f}",
                        count(r["queries_per_s"]), f"{r['jax_over_this']:.2f}", f"{r['peak_rss_GB']:.2f} GB"])),
    "export": (["export_vggt_1b_d2_196x252_s2"], [
        "runtime", "model", "input", "seconds per call", "JAX time / this", "largest difference"],
        each(lambda r: [r["runtime"], f"{r['preset']} at depth {r['depth']}", f"{r['frames']} x {r['image_size']}",
                        f"{r['seconds_per_call']:.3f}", f"{r['jax_over_this']:.2f}",
                        f"{r['max_abs_difference']:.1e}"])),
    "float16-recall": (["float16_recall"], [
        "storage", "R@1", "R@5", "R@10", "top-1 same as float32", "top-10 overlap"],
        each(lambda r: [r["storage"], f"{r['R@1']:.1f}", f"{r['R@5']:.1f}", f"{r['R@10']:.1f}",
                   percent(r["top1_agreement"]), percent(r["top10_overlap"])])),
    "approximate-recall": (["approximate_search_recall"], [
        "descriptor", "search", "R@1", "R@5", "R@10", "exact top-1 found", "exact top-10 found"],
        lambda records: [_recall_row(r) for r in records if r["model"] == "trained"]),
    "approximate-recall-untrained": (["approximate_search_recall"], [
        "descriptor", "search", "R@1", "R@5", "R@10", "exact top-1 found", "exact top-10 found"],
        lambda records: [_recall_row(r) for r in records if r["model"] == "untrained" and r["search"] == "exact"]),
    "approximate-scale": (["approximate_search_scale"], [
        "database rows", "descriptor", "search", "bytes / image", "build", "per query", "exact top-1 found",
        "exact top-10 found"],
        each(lambda r: [f"{r['database']:,}", r["dim"], r["search"], count(r["bytes_per_row"]), seconds(r["build_s"]),
                        ms(r["query_ms"]), percent(r["vs_exact@1"]), percent(r["vs_exact@10"])])),
    "approximate-sharded": (["approximate_search_sharded"], [
        "processes", "process", "database rows", "its rows", "its store", "its peak memory", "search",
        "neighbour slots unlike one process's", "queries with other neighbour sets", "largest distance difference"],
        each(lambda r: [r["processes"], r["process"], f"{r['database']:,}", f"{r['rows']:,}",
                        f"{r['store_mib']:,.0f} MiB", f"{r['peak_rss_mib']:,.0f} MiB", seconds(r["search_s"]),
                        *([f"{r['differing_slots']} of {r['slots']:,}", r["queries_with_other_sets"],
                           f"{r['max_distance_difference']:.1e}"] if r["processes"] > 1 else ["reference"] * 3)])),
    "convert-memory": (["convert_memory_safetensors", "convert_memory_pt"], [
        "source", "checkpoint", "converted (Orbax)", "peak RSS", "peak / checkpoint", "conversion time"],
        each(lambda r: [f"`.{r['format']}`", f"{r['checkpoint_GB']:.2f} GB", f"{r['converted_GB']:.2f} GB",
                   f"{r['peak_rss_GB']:.2f} GB", f"{r['peak_over_checkpoint']:.2f}", f"{r['convert_s']:.0f} s"])),
    "dropout-rng": (["dropout_rng"], [
        "train step", "random numbers", "TFLOP", "FLOP per number", "step time", "against dropout with threefry"],
        each(lambda r: [r["step"], "-" if r.get("numbers") is None else f"{r['numbers']:,}",
                        "-" if r.get("tflop") is None else f"{r['tflop']:,.3g}",
                        "-" if r.get("flop_per_number") is None else f"{r['flop_per_number']:,.0f}",
                        "-" if r.get("step_s") is None else ms(1000 * r["step_s"]),
                        "-" if r.get("relative") is None else f"{r['relative']:.2f}"])),
    "plan": (["plan"], [
        "program", "target", "batch", "compute", "attention", "remat", "memory per device", "usable", "fits",
        "largest batch", "TFLOP per step", "TPU estimate", "MFU bound", "roofline", "roofline MFU", "compile"],
        each(lambda r: [_plan_program(r), r["target"], *_plan_cells(r)])),
    "plan-roofline": (["plan"], [
        "program", "target", "batch", "remat", "memory per device", "fits", "TFLOP as run", "model TFLOP", "recomputed",
        "roofline", "MFU of the model's FLOPs", "matmuls", "attention kernels", "memory-bound fusions", "collectives",
        "the rest", "libtpu estimate"], _roofline_rows),
    "buckets": (["buckets"], ["what", "images", "size", "time", "images/s", "MiB/s"],
                each(lambda r: [r["source"], r.get("images") or "-", f"{r['MiB']:.1f} MiB", f"{r['seconds']:.2f} s",
                                count(r["images_per_s"]) if r.get("images_per_s") else "-",
                                f"{r['MiB_per_s']:.0f}"])),
    "provenance": (["provenance"], ["what is proved", "size", "time", "per million images"],
                   each(lambda r: [r["what"], r["size"], seconds(r["seconds"]),
                                   seconds(r["per_million_images_s"]) if r.get("per_million_images_s") else "-"])),
    "step-loop": (["step_loop"], [
        "code", "loop per step", "step alone", "host work per step", "host share of the loop"],
        each(lambda r: [f"{r['label']}", ms(r["loop_ms"]), ms(r["step_alone_ms"]), ms(r["host_ms"]),
                        percent(r["host_fraction"])])),
    "train-step": (["train_step_tiny_56x70_S3"], [
        "compute", "remat", "compile", "step", "images/s", "XLA temp memory"],
        each(lambda r: [r["dtype"], r["remat"], seconds(r["compile_s"]), ms(r["step_ms"]), count(r["images_per_s"]),
                   f"{r['temp_MB']:.0f} MB"])),
}


def _recall_row(r: dict) -> list:
    return [f"{r['form']} {r['dim']}", r["search"], f"{r['R@1']:.1f}", f"{r['R@5']:.1f}", f"{r['R@10']:.1f}",
            percent(r["vs_exact@1"]), percent(r["vs_exact@10"])]


def _sinkhorn_rows(records: list[dict]) -> list[list]:
    """One row per (iterations, solver), forward and forward + backward side by side."""
    latency = {(r["iters"], r["solver"], r["mode"]): r["latency_ms"] for r in records}
    keys = list(dict.fromkeys((r["iters"], r["solver"]) for r in records))
    return [[iters, solver, ms(latency[iters, solver, "forward"]), ms(latency[iters, solver, "forward+backward"])]
            for iters, solver in keys]


TABLES["sinkhorn"] = (["sinkhorn_b4_m64_n5180"], ["iterations", "solver", "forward", "forward + backward"],
                      _sinkhorn_rows)


def _read(files: list[str]) -> tuple[list[dict], list[dict]]:
    records, machines = [], []
    for name in files:
        data = json.loads((HERE / "results" / f"{name}.json").read_text())
        records += data["results"]
        machines.append(data["machine"])
    return records, machines


def _machine_line(files: list[str], machines: list[dict]) -> str:
    described = list(dict.fromkeys(f"{m['cpu']} ({m['cpu_cores']} cores, {m['device']} x {m['device_count']}, "
                                   f"jax {m['jax']})" for m in machines))
    sources = ", ".join(f"`results/{f}.json`" for f in files)
    return f"Machine: {'; '.join(described)}. From {sources}."


def render(name: str) -> str:
    files, headers, make_rows = TABLES[name]
    records, machines = _read(files)
    rows = make_rows(records)
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines) + "\n\n" + _machine_line(files, machines) + "\n"


def rewrite(text: str) -> tuple[str, list[str]]:
    """(text with every marked table rendered, the names of the tables that changed)."""
    changed = []

    def replace(match: re.Match) -> str:
        name = match["name"]
        if name not in TABLES:
            raise KeyError(f"{README}: unknown table {name!r}; known: {sorted(TABLES)}")
        body = render(name)
        if body != match["body"]:
            changed.append(name)
        return match[1] + body + match[4]

    return MARKED.sub(replace, text), changed


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a table is out of date")
    args = parser.parse_args(argv)
    text = README.read_text()
    new, changed = rewrite(text)
    if args.check:
        if changed:
            print(f"{README}: out of date with results/*.json: {', '.join(changed)}; run python "
                  f"benchmarks/tables.py", file=sys.stderr)
            return 1
        return 0
    README.write_text(new)
    print(f"{README}: rewrote {len(changed)} table(s)" + (f": {', '.join(changed)}" if changed else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
