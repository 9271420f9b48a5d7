"""A roofline estimate of a compiled program from its optimised HLO: every instruction that runs, each costed as the
larger of its FLOPs at the chip's matmul peak and its bytes at the memory bandwidth (collectives: their bytes at the
interconnect bandwidth), summed over the program with no overlap between instructions, loops counted as often as
they run. It is a lower bound that ranks variants, not a wall time: no launch overheads, no waiting for data or
other hosts, every kernel at its roofline.

XLA's GPU compiler gives no time estimate at all, and libtpu's (`cost_analysis()["optimal_seconds"]`, the same kind
of roofline) prices the Pallas kernels at about nothing, since their calls carry no cost. Here the fused attention
kernels (cuDNN's fMHA on GPU, splash on TPU) are costed from their shapes: on TPU a head_dim under the MXU's 128
lanes costs as 128, and the kernel's tokens are those it was padded to."""

from __future__ import annotations

import dataclasses
import json
import math
import re

MATMUL, ATTENTION, FUSION, COLLECTIVE, OTHER = ("matmuls", "attention kernels", "memory-bound fusions",
                                                "collectives", "the rest")
CATEGORIES = (MATMUL, ATTENTION, FUSION, COLLECTIVE, OTHER)
MXU_WIDTH = 128  # TPU: the matmul units' lanes; a smaller head_dim leaves the rest idle

_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
          "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16, "s4": 0.5, "u4": 0.5, "token": 0}
_ARRAY = re.compile(r"\b([a-z]\w*)\[([\d,]*)\]")
_LAID_OUT = re.compile(r"\b([a-z]\w*)\[([\d,]*)\](?:\{([\d,]*)(?::T\((\d+),(\d+)\))?[^}S]*(?:S\((\d+)\))?[^}]*\})?")
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id", "replica-id",
         "opt-barrier", "iota", "add-dependency", "domain"}
_COLLECTIVES = {"all-reduce", "all-gather", "reduce-scatter", "all-to-all", "collective-permute",
                "all-reduce-start", "all-gather-start", "collective-permute-start", "ragged-all-to-all"}
_ATTENTION_CALL = re.compile(r"fmha|splash_mha", re.IGNORECASE)


@dataclasses.dataclass(frozen=True)
class Chip:
    """What a device does per second: matmul FLOPs by the dtype of their operands, bytes to and from its memory,
    bytes over its links to the others."""

    peak_flops: dict
    memory_bandwidth: float
    interconnect_bandwidth: float
    platform: str  # "gpu" or "tpu"

    def matmul_peak(self, dtype: str) -> float:
        if dtype == "f32" and "float32" in self.peak_flops:
            return self.peak_flops["float32"]
        return self.peak_flops["bfloat16"]


def chip(target) -> Chip:
    """The rates of a planner target (`targets.Target`)."""
    return Chip(target.peak_flops, target.memory_bandwidth, target.interconnect_bandwidth, target.platform)


@dataclasses.dataclass(frozen=True)
class Cost:
    """One instruction of the program: its FLOPs and bytes for one execution, how often it runs, its time at the
    roofline for all of them, and what it is in the model (XLA's op metadata)."""

    name: str
    category: str
    flops: float
    bytes: float
    runs: int
    seconds: float
    op_name: str


@dataclasses.dataclass(frozen=True)
class _Instruction:
    name: str
    shape: str
    opcode: str
    operands: tuple[str, ...]
    arguments: str  # the text between the parentheses: operands, or a parameter's number
    attributes: str
    root: bool


def _arrays(shape: str) -> list[tuple[str, tuple[int, ...]]]:
    return [(dtype, tuple(int(d) for d in dims.split(",") if d)) for dtype, dims in _ARRAY.findall(shape)]


def shape_bytes(shape: str) -> float:
    """The bytes the arrays of this shape move to and from the device's memory: on TPU, where a layout tiles its
    two most minor dimensions ({1,0:T(8,128)}), each rounded up to its tile (a head_dim of 64 fills half of every
    128 lanes), and nothing for an array in an on-chip memory space (S(1), VMEM), which another instruction's
    asynchronous copy brought there."""
    return sum(size for _, size, on_chip in _laid_out(shape) if not on_chip)


def _laid_out(shape: str) -> list[tuple[str, float, bool]]:
    """(dtype, bytes in its tiled layout, whether it is in an on-chip memory space) of each array in `shape`."""
    arrays = []
    for dtype, dims, minor_to_major, rows, lanes, space in _LAID_OUT.findall(shape):
        sizes = [int(d) for d in dims.split(",") if d]
        order = [int(d) for d in minor_to_major.split(",") if d]
        if lanes and order:
            sizes[order[0]] = -(-sizes[order[0]] // int(lanes)) * int(lanes)
            if len(order) > 1:
                sizes[order[1]] = -(-sizes[order[1]] // int(rows)) * int(rows)
        arrays.append((dtype, _BYTES.get(dtype, 4) * math.prod(sizes), bool(space) and int(space) > 0))
    return arrays


def _closing(text: str, start: int) -> int:
    """The index of the parenthesis closing the one at `start`."""
    depth = 0
    for i in range(start, len(text)):
        depth += {"(": 1, ")": -1}.get(text[i], 0)
        if depth == 0:
            return i
    raise ValueError(f"unbalanced parentheses in HLO: {text[start:start + 80]!r}")


def _instruction(line: str) -> _Instruction | None:
    match = re.match(r"\s*(ROOT\s+)?%([\w.\-]+)\s*=\s*", line)
    if not match:
        return None
    rest = line[match.end():]
    shape_end = _closing(rest, 0) + 1 if rest.startswith("(") else rest.index(" ")
    shape, rest = rest[:shape_end], rest[shape_end:].lstrip()
    opcode = rest[:rest.index("(")]
    close = _closing(rest, len(opcode))
    arguments = rest[len(opcode) + 1:close]
    operands = tuple(re.findall(r"%([\w.\-]+)", arguments))
    return _Instruction(match.group(2), shape, opcode, operands, arguments, rest[close + 1:], bool(match.group(1)))


def parse_module(hlo_text: str) -> tuple[dict[str, list[_Instruction]], str]:
    """({computation name: its instructions}, the entry computation's name) of an HLO module's text."""
    computations, entry, current = {}, None, None
    for line in hlo_text.splitlines():
        header = re.match(r"(ENTRY\s+)?%([\w.\-]+)\s*\(.*\{\s*$", line)
        if current is None and header:
            current = header.group(2)
            computations[current] = []
            entry = current if header.group(1) else entry
        elif current is not None and line.strip() == "}":
            current = None
        elif current is not None:
            instruction = _instruction(line)
            if instruction:
                computations[current].append(instruction)
    if entry is None:
        raise ValueError("no ENTRY computation in the HLO text")
    return computations, entry


def _parameter_number(instruction: _Instruction) -> int:
    return int(instruction.arguments)


def _attribute(instruction: _Instruction, key: str) -> str | None:
    match = re.search(rf"\b{key}=(%[\w.\-]+|\{{[^}}]*\}}|\"[^\"]*\"|[\w.\->]+)", instruction.attributes)
    return match.group(1) if match else None


def _backend_config(instruction: _Instruction) -> dict:
    start = instruction.attributes.find("backend_config=")
    if start < 0:
        return {}
    text = instruction.attributes[start + len("backend_config="):]
    try:
        return json.JSONDecoder().raw_decode(text)[0]
    except ValueError:
        return {}


def _op_name(instruction: _Instruction) -> str:
    match = re.search(r'op_name="([^"]*)"', instruction.attributes)
    return match.group(1) if match else ""


def _dot_flops(output_shape: str, lhs_shape: str, contracting: list[int]) -> float:
    (_, out_dims), (_, lhs_dims) = _arrays(output_shape)[0], _arrays(lhs_shape)[0]
    return 2.0 * math.prod(out_dims) * math.prod(lhs_dims[d] for d in contracting)


def _dims(text: str | None) -> list[int]:
    return [int(d) for d in re.findall(r"\d+", text or "")]


def _convolution_flops(instruction: _Instruction, shapes: dict) -> float:
    """2 x output elements x (kernel spatial positions x input features of a group)."""
    labels = _attribute(instruction, "dim_labels") or ""
    kernel_labels = labels.split("_")[1].split("->")[0] if "_" in labels else ""
    _, kernel = _arrays(shapes[instruction.operands[1]])[0]
    per_output = math.prod(size for label, size in zip(kernel_labels, kernel) if label not in "o")
    _, out = _arrays(instruction.shape)[0]
    return 2.0 * math.prod(out) * per_output


def _matmul_dtype(instruction: _Instruction, shapes: dict) -> str:
    return _arrays(shapes[instruction.operands[0]])[0][0] if instruction.operands else "bf16"


class _Estimator:
    def __init__(self, computations: dict, chip: Chip):
        self.computations, self.chip = computations, chip
        self.costs: list[Cost] = []

    def run(self, computation: str, runs: int) -> None:
        instructions = self.computations[computation]
        shapes = {i.name: i.shape for i in instructions}
        by_name = {i.name: i for i in instructions}
        for instruction in instructions:
            if instruction.opcode == "while":
                self.run(_attribute(instruction, "body").lstrip("%"), runs * self._trips(instruction, by_name))
            else:
                self._one(instruction, shapes, runs)

    def _trips(self, loop: _Instruction, caller: dict) -> int:
        """How often a while loop runs its body: the compiler's known_trip_count (GPU), else the bound of its
        condition's `counter < constant` and the counter's constant start in the loop's initial tuple (TPU drops
        the count; a scan's counter steps by one)."""
        known = _backend_config(loop).get("known_trip_count")
        if known:
            return int(known["n"])
        condition = self.computations[_attribute(loop, "condition").lstrip("%")]
        named = {i.name: i for i in condition}
        root = next(i for i in condition if i.root)
        if root.opcode == "compare" and "direction=LT" in root.attributes and len(root.operands) == 2:
            counter, bound = (named.get(o) for o in root.operands)
            if counter is not None and bound is not None and bound.opcode == "constant" \
                    and counter.opcode == "get-tuple-element":
                index = int(_attribute(counter, "index"))
                start = caller.get(loop.operands[0]) if loop.operands else None
                first = caller.get(start.operands[index]) if start is not None and start.opcode == "tuple" else None
                begin = int(first.arguments) if first is not None and first.opcode == "constant" else 0
                return int(bound.arguments) - begin
        raise ValueError(f"while loop %{loop.name}: no known trip count and no `counter < constant` condition; the "
                         "roofline cannot tell how often it runs")

    def _one(self, instruction: _Instruction, shapes: dict, runs: int) -> None:
        opcode = instruction.opcode
        if opcode in _FREE or opcode.endswith("-done"):
            return
        if opcode in ("call", "async-start"):
            called = _attribute(instruction, "to_apply") or _attribute(instruction, "calls")
            self.run(called.lstrip("%"), runs)
            return
        if opcode == "conditional":  # the costliest branch: a bound
            branches = [b.lstrip("%") for b in re.findall(r"%[\w.\-]+", _attribute(instruction,
                                                                                  "branch_computations") or "")]
            self._costliest(branches, runs)
            return
        moved = self._moved_bytes(instruction, shapes)
        if opcode in _COLLECTIVES:
            self._add(instruction, COLLECTIVE, 0.0, moved, runs, self._collective_seconds(instruction, moved))
            return
        category, flops, peak = self._compute(instruction, shapes)
        seconds = max(flops / peak if flops else 0.0, moved / self.chip.memory_bandwidth)
        self._add(instruction, category, flops, moved, runs, seconds)

    def _moved_bytes(self, instruction: _Instruction, shapes: dict) -> float:
        """The bytes an instruction reads and writes: its operands and outputs, except what it only slices (a
        dynamic-slice reads its slice, as a loop over stacked layers does) and what it updates in place (a
        dynamic-update-slice writes its update)."""
        opcode = instruction.opcode
        if opcode == "copy-start":  # (destination, source, context): the source's bytes in, the destination's out
            return shape_bytes(instruction.shape)
        if opcode == "slice-start":  # ((source), slice, context): the slice read, and written where it goes
            _, (_, size, on_chip), *_ = _laid_out(instruction.shape)
            return size + (0.0 if on_chip else size)
        if opcode == "dynamic-slice":
            return 2 * shape_bytes(instruction.shape)
        if opcode == "dynamic-update-slice":
            return 2 * shape_bytes(shapes.get(instruction.operands[1], ""))
        operands = [shape_bytes(shapes.get(o, "")) for o in instruction.operands]
        output = self._output_bytes(instruction)
        if opcode == "fusion":
            operands, output = self._fusion_use(_attribute(instruction, "calls").lstrip("%"), operands, output)
        return sum(operands) + output

    def _fusion_use(self, computation: str, operands: list[float], output: float) -> tuple[list[float], float]:
        """The operand and output bytes a fusion really moves: a parameter read only through slices counts the
        slices; one updated in place by the root's dynamic-update-slice counts nothing, and the output its
        update."""
        instructions = self.computations.get(computation, [])
        by_name = {i.name: i for i in instructions}
        index = {i.name: _parameter_number(i) for i in instructions if i.opcode == "parameter"}
        users: dict[str, list[_Instruction]] = {name: [] for name in index}
        for i in instructions:
            for o in i.operands:
                if o in users:
                    users[o].append(i)
        operands = list(operands)
        for name, number in index.items():
            if number < len(operands) and users[name] and all(u.opcode in ("dynamic-slice", "slice")
                                                               and u.operands[0] == name for u in users[name]):
                operands[number] = sum(shape_bytes(u.shape) for u in users[name])
        root = next((i for i in instructions if i.root), None)
        if root is not None and root.opcode == "dynamic-update-slice" and root.operands[0] in index:
            number = index[root.operands[0]]
            if number < len(operands):
                operands[number] = 0.0
            output = shape_bytes(by_name[root.operands[1]].shape) if root.operands[1] in by_name else output
        return operands, output

    def _costliest(self, computations: list[str], runs: int) -> None:
        trials = []
        for computation in computations:
            branch = _Estimator(self.computations, self.chip)
            branch.run(computation, runs)
            trials.append(branch.costs)
        self.costs += max(trials, key=lambda costs: sum(c.seconds for c in costs), default=[])

    def _output_bytes(self, instruction: _Instruction) -> float:
        arrays = _laid_out(instruction.shape)
        if instruction.opcode == "custom-call" and len(arrays) > 1 and arrays[-1][0] in ("s8", "u8"):
            arrays = arrays[:-1]  # a kernel's scratch workspace, not data it moves
        return sum(size for _, size, on_chip in arrays if not on_chip)

    def _compute(self, instruction: _Instruction, shapes: dict) -> tuple[str, float, float]:
        """(category, FLOPs, the FLOP/s they run at) of a non-collective instruction."""
        opcode, chip = instruction.opcode, self.chip
        if opcode == "dot":
            flops = _dot_flops(instruction.shape, shapes[instruction.operands[0]],
                               _dims(_attribute(instruction, "lhs_contracting_dims")))
            return MATMUL, flops, chip.matmul_peak(_matmul_dtype(instruction, shapes))
        if opcode == "convolution":
            return MATMUL, _convolution_flops(instruction, shapes), chip.matmul_peak(_matmul_dtype(instruction, shapes))
        if opcode == "fusion":
            fused = _attribute(instruction, "calls").lstrip("%")
            flops, dtype = self._fused_matmul_flops(fused)
            return (MATMUL, flops, chip.matmul_peak(dtype)) if flops else (FUSION, 0.0, 1.0)
        if opcode == "custom-call":
            return self._custom_call(instruction, shapes)
        return OTHER, 0.0, 1.0

    def _fused_matmul_flops(self, computation: str) -> tuple[float, str]:
        """The dots and convolutions inside a fusion (and fusions within it), and their operands' dtype."""
        instructions = self.computations.get(computation, [])
        shapes = {i.name: i.shape for i in instructions}
        flops, dtype = 0.0, "bf16"
        for instruction in instructions:
            if instruction.opcode in ("dot", "convolution"):
                _, more, _ = self._compute(instruction, shapes)
                flops, dtype = flops + more, _matmul_dtype(instruction, shapes)
            elif instruction.opcode == "fusion":
                more, inner = self._fused_matmul_flops(_attribute(instruction, "calls").lstrip("%"))
                flops, dtype = flops + more, inner if more else dtype
        return flops, dtype

    def _custom_call(self, instruction: _Instruction, shapes: dict) -> tuple[str, float, float]:
        target = (_attribute(instruction, "custom_call_target") or "").strip('"')
        config = _backend_config(instruction)
        if "gemm_backend_config" in config:  # cuBLAS
            numbers = config["gemm_backend_config"]["dot_dimension_numbers"]
            flops = _dot_flops(instruction.shape, shapes[instruction.operands[0]],
                               [int(d) for d in numbers["lhs_contracting_dimensions"]])
            return MATMUL, flops, self.chip.matmul_peak(_matmul_dtype(instruction, shapes))
        if "$conv" in target:  # cuDNN's convolutions, with the convolution's window and dim_labels
            return MATMUL, _convolution_flops(instruction, shapes), \
                self.chip.matmul_peak(_matmul_dtype(instruction, shapes))
        if _ATTENTION_CALL.search(target) or _ATTENTION_CALL.search(instruction.name):
            return ATTENTION, attention_flops(instruction, shapes, config, self.chip.platform), \
                self.chip.matmul_peak("bf16")
        return OTHER, 0.0, 1.0

    def _collective_seconds(self, instruction: _Instruction, moved: float) -> float:
        """A ring's traffic: an all-reduce sends and receives 2 (n - 1) / n of its data, an all-gather or a
        reduce-scatter (n - 1) / n of the larger side; the others their bytes."""
        group = _group_size(instruction)
        data = self._output_bytes(instruction)
        if instruction.opcode.startswith("all-reduce"):
            traffic = 2 * (group - 1) / group * data
        elif instruction.opcode.startswith(("all-gather", "reduce-scatter")):
            traffic = (group - 1) / group * max(data, moved - data)
        else:
            traffic = moved / 2
        return traffic / self.chip.interconnect_bandwidth

    def _add(self, instruction: _Instruction, category: str, flops: float, moved: float, runs: int,
             seconds: float) -> None:
        self.costs.append(Cost(instruction.name, category, flops, moved, runs, seconds * runs,
                               _op_name(instruction)))


def _group_size(instruction: _Instruction) -> int:
    """Devices in each of the collective's replica groups: listed ({{0,1},{2,3}}), in the iota form ([2,2]<=[4]),
    or as the mesh axes they span (mesh['axis_0'=2,'axis_1'=4] {'axis_0'}: the product of those axes' sizes)."""
    text = instruction.attributes
    mesh = re.search(r"replica_groups=mesh\[([^\]]*)\]\s*\{([^}]*)\}", text)
    if mesh:
        sizes = {name: int(size) for name, size in re.findall(r"'([^']+)'=(\d+)", mesh.group(1))}
        return math.prod(sizes[name] for name in re.findall(r"'([^']+)'", mesh.group(2)))
    iota = re.search(r"replica_groups=\[([\d,]+)\]<=", text)
    if iota:
        return int(iota.group(1).split(",")[-1])
    listed = re.search(r"replica_groups=\{\{([\d,]*)\}", text)
    if listed:
        return max(len(listed.group(1).split(",")), 1)
    pairs = re.search(r"source_target_pairs=\{(.*?)\}\s*[,}]", text)
    return 2 if pairs else 1


def attention_flops(instruction: _Instruction, shapes: dict, config: dict, platform: str) -> float:
    """The matmul FLOPs of a fused attention call from its shapes: the forward pass is two of 2 x batch x heads x
    queries x keys x head_dim each (scores, then values); cuDNN's backward five (the scores again, then the
    gradients of values, probabilities, queries and keys), splash's dq kernel three and its dkv kernel four."""
    name = instruction.name + (_attribute(instruction, "custom_call_target") or "")
    if "cudnn_fmha_backend_config" in config:
        fmha = config["cudnn_fmha_backend_config"]
        batch, heads, queries, keys = (int(d) for d in fmha["intermediate_tensor_shape"]["dimensions"])
        head_dim = _arrays(shapes[instruction.operands[0]])[0][1][-1]  # cuDNN takes it as q's minor dimension
        matmuls = 5 if "Backward" in name else 2
    else:  # splash: q, k and v are (batch, heads, tokens, head_dim), padded to the kernel's blocks
        four_d = [_arrays(shapes[o])[0][1] for o in instruction.operands if len(_arrays(shapes.get(o, ""))) == 1
                  and len(_arrays(shapes[o])[0][1]) == 4]
        if not four_d:
            return 0.0
        batch, heads, queries, head_dim = four_d[0]
        keys = four_d[1][2] if len(four_d) > 1 else queries
        matmuls = 3 if "_dq" in name else (4 if "_dkv" in name else 2)
    if platform == "tpu":
        head_dim = -(-head_dim // MXU_WIDTH) * MXU_WIDTH
    return matmuls * 2.0 * batch * heads * queries * keys * head_dim


def estimate(hlo_text: str, chip: Chip) -> list[Cost]:
    """The cost of every instruction the compiled program runs (its optimised HLO text, `compiled.as_text()`)."""
    computations, entry = parse_module(hlo_text)
    estimator = _Estimator(computations, chip)
    estimator.run(entry, 1)
    return estimator.costs


def breakdown(costs: list[Cost]) -> dict[str, float]:
    """Seconds by category (every category, in CATEGORIES' order); they add up to the estimate."""
    return {category: sum(c.seconds for c in costs if c.category == category) for category in CATEGORIES}


def costliest(costs: list[Cost], count: int = 10) -> list[Cost]:
    return sorted(costs, key=lambda c: -c.seconds)[:count]
