"""A policy as one dependency-free C99 source and header (``ampc_policy.c`` / ``ampc_policy.h``).

The generated code evaluates exactly what :meth:`ampc.policy.Policy.forward` does, in float32::

    x_n = (x - state_centre) / state_half           # the training box
    h   = act(W_k^T h + b_k)  for each hidden layer  # relu, tanh or elu
    z   = W_out^T h + b_out                          # normalised controls
    u   = min(max(control_centre + control_half * z, control_low), control_high)

Design choices, for a controller that runs in a loop on a small computer:

* no dynamic allocation, no globals written, reentrant; the work arrays live on the stack (their
  size is printed in the header);
* weights are ``static const float`` arrays stored input-major (``w[j][i]`` multiplies input
  ``j`` into output ``i``), so that each layer is a sequence of contiguous ``axpy`` updates that
  gcc and clang vectorise without ``-ffast-math``;
* after a ReLU the inputs that are exactly zero are skipped (compacted branch-free into an index
  list first); a zero input adds nothing, so this is exact, and it roughly halves the work of the
  wide hidden layers;
* the inputs are taken eight at a time (the last group padded with zero inputs), so each output
  accumulator is loaded and stored once per eight inputs rather than once per input; the
  update is an out-of-line helper, because inlined, gcc -O3 fuses two groups' loops
  (unroll-and-jam) into one it no longer vectorises;
* ``<math.h>`` is included only for ``tanh`` (``tanhf``) and ``elu`` (``expm1f``).

A parametric policy (the spec's ``parameter_names``) gets the entry point
``void ampc_policy(const float state[AMPC_NX], const float param[AMPC_NP], float control[AMPC_NU])``,
the parameters normalised with their ranges (``p_n = (p - param_centre) / param_half``) and read
by the first layer after the states; a state-only policy's files are as they were before.  The
header of an input-rate policy (its last ``nu`` states named ``<control>_prev``) says that those
inputs are the previous control, to be fed back from the last call's output.

Float32 sums are formed in another order than PyTorch's, so outputs differ from the PyTorch
policy by float32 rounding only (about ``1e-6`` of the control range).

:func:`c_export_quantized` writes the int8 / int16 policy of :mod:`ampc.export.quantized`
instead: the same header interface (``AMPC_PRECISION`` says which), 32-bit integer
accumulation, a fixed-point requantisation per output, and no ``<math.h>``. The first layer is
one dot product per output (weights output-major; ``SMLAD``, two 16-bit products per instruction,
where the core has the DSP extension: Cortex-M4, M7, M33); the layers after a ReLU skip the zero
inputs as the float code does (weights input-major, four nonzero inputs per pass over the int32
accumulators), which on the M4 takes fewer instructions than a dense ``SMLAD`` loop (about
450k against 810k per call for the int8 4-512-512-2 network with random weights). A parametric
policy's integer C has the float one's entry point (with ``param[AMPC_NP]``): the parameters are
quantized after the states, as :mod:`ampc.export.quantized` describes; a state-only policy's files
are as they were before.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

import ampc
from ampc.errors import AmpcError
from ampc.plants import previous_control_names

if TYPE_CHECKING:
    from ampc.export.quantized import QuantizedPolicy
    from ampc.policy.mlp import Policy
    from ampc.policy.spec import PolicySpec

#: How many inputs one pass over a layer's accumulators takes (at most).
_GROUP = 8
#: Per-activation C: the statement applied to ``h[i]``, and whether ``<math.h>`` is needed.
_ACTIVATION_C = {
    "relu": ("h{k}[i] = h{k}[i] < 0.0f ? 0.0f : h{k}[i];", False),
    "tanh": ("h{k}[i] = tanhf(h{k}[i]);", True),
    "elu": ("h{k}[i] = h{k}[i] > 0.0f ? h{k}[i] : expm1f(h{k}[i]);", True),
}


@dataclass(frozen=True)
class CExport:
    """The text of the generated C files.

    :param header: contents of ``ampc_policy.h``.
    :param source: contents of ``ampc_policy.c``.
    :param needs_libm: whether the source calls ``<math.h>`` functions (link with ``-lm``).
    :param stack_bytes: bytes of work arrays one call puts on the stack.
    """

    header: str
    source: str
    needs_libm: bool
    stack_bytes: int


@dataclass(frozen=True)
class _Layer:
    weight: np.ndarray  # (n_in, n_out), input-major
    bias: np.ndarray  # (n_out,)


def _vector_tables(spec: PolicySpec, value: Callable[[str], np.ndarray], states: Sequence[str],
                   controls: Sequence[str], params: Sequence[str]) -> list[str]:
    """``static const float ampc_<name>[n]`` lines: per-state, per-control and (with parameters)
    per-parameter vectors, ``value(name)`` each."""
    lines = []
    for names, n in ((states, spec.nx), (controls, spec.nu), (params if spec.np else (), spec.np)):
        for name in names:
            lines.append(f"static const float ampc_{name}[{n}] = {{{_floats(value(name), per_line=8)}}};")
    return lines


def _floats(values: np.ndarray, per_line: int = 6, indent: str = "    ") -> str:
    """C float literals that round-trip float32 exactly (9 significant digits), comma separated.

    A 2-D array gives one brace-enclosed row per first index (``{...}, {...}``).
    """
    values = np.asarray(values, dtype=np.float32)
    if not np.all(np.isfinite(values)):
        raise AmpcError("the policy holds non-finite weights (inf or NaN): retrain it; it cannot be exported")
    if values.ndim == 2:
        inner = indent + "    "
        return (",\n" + indent).join("{" + ("\n" + inner if len(row) > per_line else "")
                                      + _floats(row, per_line, inner) + "}" for row in values)
    text = [t if ("." in t or "e" in t) else t + ".0" for t in (f"{float(v):.9g}" for v in values.ravel())]
    lines = [", ".join(t + "f" for t in text[i:i + per_line]) for i in range(0, len(text), per_line)]
    return (",\n" + indent).join(lines)


def _c_string(text: str) -> str:
    """A C string literal for a name (printable ASCII only; quotes and backslashes escaped)."""
    if not all(32 <= ord(c) < 127 for c in text):
        raise AmpcError(f"name {text!r} has characters outside printable ASCII: rename it to export to C")
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _comment(text: str) -> str:
    """Text safe inside a C block comment."""
    return text.replace("*/", "* /")


def _layers(state_dict: dict[str, np.ndarray], n_layers: int) -> list[_Layer]:
    linear = sorted({int(m.group(1)) for k in state_dict if (m := re.fullmatch(r"net\.(\d+)\.weight", k))})
    if len(linear) != n_layers:
        raise AmpcError(f"the policy has {len(linear)} linear layers, its spec says {n_layers}")
    return [_Layer(weight=np.ascontiguousarray(state_dict[f"net.{i}.weight"].T, dtype=np.float32),
                   bias=np.asarray(state_dict[f"net.{i}.bias"], dtype=np.float32)) for i in linear]


def _group(n_in: int) -> int:
    """How many inputs one accumulator pass takes for a layer with ``n_in`` inputs."""
    return min(_GROUP, n_in)


def _helper(group: int, n_out: int) -> list[str]:
    """C of ``acc[0..n_out) += sum_g w[g][i] * x[g]``, one pass over the accumulators per group.

    Kept out of line (``noinline`` under gcc/clang): inlined, gcc -O3 fuses the loops of two
    consecutive groups (unroll-and-jam) into one it no longer vectorises, three times slower.
    """
    terms = " + ".join(f"w[{g}][i] * x[{g}]" for g in range(group))
    return _axpy(f"ampc_axpy{group}_{n_out}", "float", "float", "float", group, n_out, [], terms, "")


def _axpy(name: str, t_acc: str, t_weight: str, t_x: str, group: int, n_out: int, locals_: list[str], terms: str,
          note: str) -> list[str]:
    """C of a helper ``acc[i] += sum_g w[g][i] * x[g]`` for ``i < n_out`` (its ``locals_`` first)."""
    return [f"/* acc[i] += w[0][i] * x[0] + ... + w[{group - 1}][i] * x[{group - 1}] for i < {n_out}{note} */",
            f"static AMPC_NOINLINE void {name}({t_acc} *restrict acc, const {t_weight} *const *restrict w, "
            f"const {t_x} *restrict x)", "{", *locals_, "    int i;", f"    for (i = 0; i < {n_out}; ++i)",
            f"        acc[i] += {terms};", "}"]


def _dense(k: int, layer: _Layer, sparse_input: bool) -> list[str]:
    """C statements: ``h{k+1} = W_k^T h{k} + b_k`` (no activation).

    The inputs (all of them, or only the nonzero ones when ``sparse_input``) go to the helper in
    groups; the last group is padded with zero inputs, which add exactly nothing.
    """
    n_in, n_out = layer.weight.shape
    group = _group(n_in)
    src, dst, w = f"h{k}", f"h{k + 1}", f"ampc_w{k}"
    lines = [f"    /* layer {k}: {n_in} -> {n_out} */",
             f"    for (i = 0; i < {n_out}; ++i) {dst}[i] = ampc_b{k}[i];"]
    if sparse_input:
        lines += ["    n = 0;  /* the nonzero inputs, compacted without branches; zeros add nothing */",
                  f"    for (j = 0; j < {n_in}; ++j) {{ nz[n] = j; n += {src}[j] != 0.0f; }}"]
        count, index = "n", "nz[j + g]"
    else:
        count, index = str(n_in), "j + g"
    lines += [f"    for (j = 0; j < {count}; j += {group}) {{", f"        for (g = 0; g < {group}; ++g) {{"]
    if sparse_input or n_in % group:
        lines += [f"            const int in = j + g < {count};",
                  f"            w[g] = {w}[in ? {index} : 0];",
                  f"            x[g] = in ? {src}[{index}] : 0.0f;"]
    else:
        lines += [f"            w[g] = {w}[{index}];", f"            x[g] = {src}[{index}];"]
    lines += [
        "        }",
        f"        ampc_axpy{group}_{n_out}({dst}, w, x);",
        "    }",
    ]
    return lines


def _header(spec: PolicySpec, units: tuple[Sequence[str], Sequence[str]] | None, weights_sha256: str,
            training_data: str | None, *, precision: str, network: str, formula: list[str], stack_bytes: int,
            link: str, extra_defines: Sequence[str] = ()) -> str:
    """The text of ``ampc_policy.h`` (the same interface for every precision)."""
    widths = (spec.nx, *spec.hidden, spec.nu)
    sunits, cunits = units if units is not None else (("?",) * spec.nx, ("?",) * spec.nu)

    def rows(names: Sequence[str], unit_list: Sequence[str], box: Sequence[tuple[float, float]],
             what: str) -> list[str]:
        out = []
        for i, (name, unit, (lo, hi)) in enumerate(zip(names, unit_list, box)):
            out.append(f" *   [{i}] {_comment(name):<10} {_comment(unit):<8} {what} [{lo:g}, {hi:g}]")
        return out

    arch = "-".join(str(w) for w in widths)
    if spec.np:  # the first layer reads the states and the parameters
        arch = f"{spec.nx}+{spec.np}-" + arch.partition("-")[2]
    param_rows: list[str] = []
    if spec.np:
        punits = spec.parameter_units or ("?",) * spec.np
        param_rows = [" * Input param[AMPC_NP], physical units, after the state (the network reads [state, param]);",
                      " * parameters outside their training range are not clipped:",
                      *rows(spec.parameter_names, punits, spec.parameter_ranges, "training range"),
                      " * The C entry cannot check its inputs: pass AMPC_NX states and AMPC_NP parameters, in the",
                      " * order above (ampc's Python and ONNX runtimes refuse a wrong count; main.c checks its input).",
                      ]
    comment = [
        f"/* ampc_policy.h: a neural-network policy exported by ampc {ampc.__version__} "
        f"(`ampc export --format c --precision {precision}`).",
        " * Generated file: regenerate it from the policy folder rather than editing it.",
        " *",
        f" * Plant: {_comment(spec.plant)}",
        f" * Network: {arch}, {network}",
        f" * Weights: policy.safetensors sha256 {weights_sha256}",
        *([f" * Training data: content hash {_comment(training_data)}"] if training_data else []),
        " *",
        " * Input state[AMPC_NX], physical units; states outside the training box are not clipped:",
        *rows(spec.state_names, sunits, spec.state_box, "training box"),
        *_previous_control_rows(spec),
        *param_rows,
        " * Output control[AMPC_NU], saturated to the bounds:",
        *rows(spec.control_names, cunits, spec.control_bounds, "bounds"),
        " *",
        *formula,
        f" * No dynamic allocation, reentrant; one call uses {stack_bytes} bytes of stack for work arrays.",
        f" * Link with {link}.",
        " */",
    ]
    return "\n".join([
        *comment,
        "#ifndef AMPC_POLICY_H",
        "#define AMPC_POLICY_H",
        "",
        "#ifdef __cplusplus",
        'extern "C" {',
        "#endif",
        "",
        f"#define AMPC_NX {spec.nx}  /* states (network inputs) */",
        *([f"#define AMPC_NP {spec.np}  /* parameters (network inputs after the states) */"] if spec.np else []),
        f"#define AMPC_NU {spec.nu}  /* controls (network outputs) */",
        f'#define AMPC_PRECISION "{precision}"',
        f'#define AMPC_WEIGHTS_SHA256 "{weights_sha256}"',
        *extra_defines,
        "",
        "/* Names, in input / output order. */",
        "extern const char *const ampc_state_names[AMPC_NX];",
        "extern const char *const ampc_control_names[AMPC_NU];",
        "/* The training box (low, high) per state and the control bounds (low, high) per control. */",
        "extern const float ampc_state_box[AMPC_NX][2];",
        "extern const float ampc_control_bounds[AMPC_NU][2];",
        *_param_declarations(spec),
        "",
        *_entry_declaration(spec),
        "",
        "#ifdef __cplusplus",
        "}",
        "#endif",
        "",
        "#endif /* AMPC_POLICY_H */",
        "",
    ])


def _previous_control_rows(spec: PolicySpec) -> list[str]:
    """The header's note on the previous-control inputs of an input-rate policy: its last
    ``nu`` states named ``<control>_prev`` (:meth:`ampc.plants.Plant.with_previous_control`)."""
    nx, nu = spec.nx, spec.nu
    prev = previous_control_names(spec.control_names)
    if nx <= nu or tuple(spec.state_names[nx - nu:]) != prev:
        return []
    where = f"state[{nx - nu}]" if nu == 1 else f"state[{nx - nu}..{nx - 1}]"
    return [f" * {where} ({_comment(', '.join(prev))}) are the previous control, not measurements: the",
            " * teacher penalised input changes, so the control depends on the one applied before. At every",
            " * call pass the control[] the previous call returned (what was applied, within the bounds), in",
            " * control[]'s order; before the first call, the values the actuators hold.",
            ]


def _signature(spec: PolicySpec) -> str:
    """The C signature of the entry point: with ``param[AMPC_NP]`` for a parametric policy."""
    if spec.np:
        return "void ampc_policy(const float state[AMPC_NX], const float param[AMPC_NP], float control[AMPC_NU])"
    return "void ampc_policy(const float state[AMPC_NX], float control[AMPC_NU])"


def _entry_declaration(spec: PolicySpec) -> list[str]:
    """The header's comment and prototype of the entry point."""
    if spec.np:
        return ["/* The control for one state and parameter vector: control = policy(state, param), within",
                " * the control bounds. A NaN in state or param gives NaN controls. */", _signature(spec) + ";"]
    return ["/* The control for one state: control = policy(state), within the control bounds.",
            " * A NaN in state gives NaN controls. */", _signature(spec) + ";"]


def _param_declarations(spec: PolicySpec) -> list[str]:
    """The header's declarations of the parameter tables (none for a state-only policy)."""
    if not spec.np:
        return []
    return ["/* The parameters' names, in input order, and their training ranges (low, high). */",
            "extern const char *const ampc_param_names[AMPC_NP];",
            "extern const float ampc_param_ranges[AMPC_NP][2];"]


def _param_tables(spec: PolicySpec) -> list[str]:
    """C definitions of the parameter names and ranges (none for a state-only policy)."""
    if not spec.np:
        return []
    return ["const char *const ampc_param_names[AMPC_NP] = {" + ", ".join(map(_c_string, spec.parameter_names)) + "};",
            "const float ampc_param_ranges[AMPC_NP][2] = {\n    "
            + _floats(np.asarray(spec.parameter_ranges), per_line=2) + "};"]


def _interface_tables(spec: PolicySpec) -> list[str]:
    """C definitions of the names, the training box and the control bounds."""
    return [
        "const char *const ampc_state_names[AMPC_NX] = {" + ", ".join(map(_c_string, spec.state_names)) + "};",
        "const char *const ampc_control_names[AMPC_NU] = {" + ", ".join(map(_c_string, spec.control_names)) + "};",
        "const float ampc_state_box[AMPC_NX][2] = {\n    " + _floats(np.asarray(spec.state_box), per_line=2) + "};",
        "const float ampc_control_bounds[AMPC_NU][2] = {\n    "
        + _floats(np.asarray(spec.control_bounds), per_line=2) + "};",
        *_param_tables(spec),
    ]


def _ints(values: np.ndarray, per_line: int = 16, indent: str = "    ") -> str:
    """C integer literals, comma separated; a 2-D array gives one brace-enclosed row per first index."""
    values = np.asarray(values)
    if values.ndim == 2:
        inner = indent + "    "
        return (",\n" + indent).join("{" + ("\n" + inner if len(row) > per_line else "")
                                      + _ints(row, per_line, inner) + "}" for row in values)
    text = [str(int(v)) for v in values.ravel()]
    return (",\n" + indent).join(", ".join(text[i:i + per_line]) for i in range(0, len(text), per_line))


def c_export(policy: Policy, *, units: tuple[Sequence[str], Sequence[str]] | None = None,
             weights_sha256: str = "unknown", training_data: str | None = None) -> CExport:
    """Generate the C header and source of ``policy``.

    :param policy: an :class:`ampc.policy.Policy` (its float32 state dict is what is written).
    :param units: ``(state_units, control_units)`` for the header comment; ``None``: unknown.
    :param weights_sha256: sha256 of the ``policy.safetensors`` the weights came from (it goes
        into the header comment and the ``AMPC_WEIGHTS_SHA256`` macro).
    :param training_data: content hash of the training data set, for the header comment.
    :returns: the files' text; write them with :func:`write_c`.
    """
    spec = policy.spec
    state = {k: v.detach().to("cpu").float().numpy() for k, v in policy.state_dict().items()}
    layers = _layers(state, len(spec.hidden) + 1)
    act_stmt, needs_libm = _ACTIVATION_C[spec.activation]
    widths = (spec.n_inputs, *spec.hidden, spec.nu)
    n_hidden = len(spec.hidden)
    group = max(_group(n_in) for n_in in widths[:-1])
    sparse = spec.activation == "relu" and n_hidden > 0
    stack_bytes = 4 * sum(widths) + (4 * max(spec.hidden) if sparse else 0) + (8 + 4) * group

    header = _header(spec, units, weights_sha256, training_data, precision="float32",
                     network=f"{spec.activation} hidden layers, float32 ({policy.parameter_count():,} weights)",
                     formula=[" * u = min(max(c_u + h_u * mlp((x - c_x) / h_x), u_low), u_high), with c and h the centres",
                              " * and half-widths of the training box and of the control bounds."] if not spec.np else
                     [" * u = min(max(c_u + h_u * mlp([(x - c_x) / h_x, (p - c_p) / h_p]), u_low), u_high), with c and h",
                      " * the centres and half-widths of the training box, of the parameter ranges and of the control",
                      " * bounds."],
                     stack_bytes=stack_bytes,
                     link='-lm (tanhf / expm1f from <math.h>)' if needs_libm else 'nothing: the code needs no library')

    src = [f"/* ampc_policy.c: generated by ampc {ampc.__version__} from policy.safetensors sha256",
           f" * {weights_sha256}; see ampc_policy.h. */",
           '#include "ampc_policy.h"', ""]
    if needs_libm:
        src += ["#include <math.h>", ""]
    src += [*_interface_tables(spec), "", "/* Normalisation and saturation, the float32 values PyTorch uses. */"]
    src += _vector_tables(spec, lambda name: state[name], ("state_centre", "state_half"),
                          ("control_centre", "control_half", "control_low", "control_high"),
                          ("param_centre", "param_half"))
    src += ["", "#if defined(__GNUC__)", "#define AMPC_NOINLINE __attribute__((noinline))", "#else",
            "#define AMPC_NOINLINE", "#endif"]
    for key in dict.fromkeys((_group(l.weight.shape[0]), l.weight.shape[1]) for l in layers):
        src += ["", *_helper(*key)]
    for k, layer in enumerate(layers):
        n_in, n_out = layer.weight.shape
        src += ["", f"/* layer {k}: w[j][i] multiplies input j into output i ({n_in} x {n_out}, input-major). */",
                f"static const float ampc_w{k}[{n_in}][{n_out}] = {{\n    {_floats(layer.weight)}}};",
                f"static const float ampc_b{k}[{n_out}] = {{\n    {_floats(layer.bias)}}};"]

    body = [f"    float h0[{spec.n_inputs}];"]
    body += [f"    float h{k + 1}[{w}];" for k, w in enumerate((*spec.hidden, spec.nu))]
    if sparse:
        body.append(f"    int nz[{max(spec.hidden)}], n;")
    body += [f"    const float *w[{group}];", f"    float x[{group}];", "    int i, j, g;", "", "    /* normalise with the training box */",
             f"    for (i = 0; i < {spec.nx}; ++i) h0[i] = (state[i] - ampc_state_centre[i]) / ampc_state_half[i];"]
    if spec.np:
        body += ["    /* the parameters after the states, normalised with their training ranges */",
                 f"    for (i = 0; i < {spec.np}; ++i) h0[{spec.nx} + i] = (param[i] - ampc_param_centre[i]) / "
                 "ampc_param_half[i];"]
    for k, layer in enumerate(layers):
        body += _dense(k, layer, sparse_input=sparse and k > 0)
        if k < n_hidden:
            body.append(f"    for (i = 0; i < {layer.weight.shape[1]}; ++i) {act_stmt.format(k=k + 1)}")
    out = f"h{len(layers)}"
    body += ["", "    /* back to physical units, saturated to the bounds (a NaN stays NaN) */",
             f"    for (i = 0; i < {spec.nu}; ++i) {{",
             f"        float u = ampc_control_centre[i] + ampc_control_half[i] * {out}[i];",
             "        u = u < ampc_control_low[i] ? ampc_control_low[i] : u;",
             "        control[i] = u > ampc_control_high[i] ? ampc_control_high[i] : u;",
             "    }"]
    src += ["", _signature(spec), "{", *body, "}", ""]
    return CExport(header=header, source="\n".join(src), needs_libm=needs_libm, stack_bytes=stack_bytes)


#: How many nonzero inputs one pass over a hidden layer's int32 accumulators takes.
_INT_GROUP = 4
#: The dot-product helper of each (precision, first layer) pair.
_DOT_NAME = {("int8", True): "ampc_dot_s8s8", ("int8", False): "ampc_dot_s8u8",
             ("int16", True): "ampc_dot_s16", ("int16", False): "ampc_dot_s16"}
_DSP_NOTE = ("/* Where the core has the DSP extension, four (int8) or two (int16) products per step with",
             " * SMLAD; integer sums do not depend on their order and no partial sum can leave int32, so",
             " * the result is the same as the plain loop's. */")
def _dot_c(name: str, w_type: str, x_type: str, loads: list[str], steps: list[str]) -> list[str]:
    """C of one dot-product helper, ``acc + sum_j w[j] * x[j]`` in 32 bits: the DSP loop over blocks
    of four entries (its ``loads`` and SMLAD ``steps``) where the core has it, then the plain loop."""
    return [*_DSP_NOTE,
            f"static int32_t {name}(const {w_type} *w, const {x_type} *x, int n, int32_t acc)",
            "{", "    int j = 0;", "#if defined(__ARM_FEATURE_DSP)", "    const int blocks = n / 4;",
            "    for (; j < 4 * blocks; j += 4) {", *(f"        {line}" for line in loads + steps), "    }",
            "#endif", "    for (; j < n; ++j) acc += (int32_t)w[j] * (int32_t)x[j];", "    return acc;", "}"]


def _dot_s8(name: str, x_type: str, extend: str) -> list[str]:
    """An int8-weight helper: four products per block, the inputs widened by ``extend``."""
    return _dot_c(name, "int8_t", x_type, ["uint32_t wv, xv;", "memcpy(&wv, w + j, 4);", "memcpy(&xv, x + j, 4);"],
                  [f"acc = __smlad(__sxtb16(wv), {extend}(xv), acc);",
                   f"acc = __smlad(__sxtb16((wv >> 8) | (wv << 24)), {extend}((xv >> 8) | (xv << 24)), acc);"])


#: C of the dot-product helpers: acc + sum_j w[j] * x[j] in 32 bits.
_DOT_C = {
    "ampc_dot_s8u8": _dot_s8("ampc_dot_s8u8", "uint8_t", "__uxtb16"),
    "ampc_dot_s8s8": _dot_s8("ampc_dot_s8s8", "int8_t", "__sxtb16"),
    "ampc_dot_s16": _dot_c("ampc_dot_s16", "int16_t", "int16_t",
                           ["uint32_t w0, w1, x0, x1;", "memcpy(&w0, w + j, 4);", "memcpy(&w1, w + j + 2, 4);",
                            "memcpy(&x0, x + j, 4);", "memcpy(&x1, x + j + 2, 4);"],
                           ["acc = __smlad(w0, x0, acc);", "acc = __smlad(w1, x1, acc);"]),
}


def c_export_quantized(quantized: QuantizedPolicy, *, units: tuple[Sequence[str], Sequence[str]] | None = None,
                       weights_sha256: str = "unknown", training_data: str | None = None) -> CExport:
    """Generate the C header and source of an int8 / int16 policy: integer-only inner loops.

    The arithmetic is :meth:`ampc.export.quantized.QuantizedPolicy.forward`'s, operation for
    operation (see :mod:`ampc.export.quantized` for the scheme), so the outputs are equal bit for
    bit when the C is compiled without FMA contraction of the float boundary (``-std=c99`` and
    ``-ffp-contract=off`` do that; the test vectors check it at start). Integer sums do not
    depend on their order, and every partial sum stays within the layer's proven int32 bound, so
    the loop structure (see the module docstring) is free; the 64-bit product of the
    requantisation is one per output.

    :param quantized: a :class:`ampc.export.quantized.QuantizedPolicy`.
    :param units: ``(state_units, control_units)`` for the header comment; ``None``: unknown.
    :param weights_sha256: sha256 of the float ``policy.safetensors`` it was quantized from.
    :param training_data: content hash of the training data set, for the header comment.
    """
    from ampc.export.quantized import C_TYPES

    spec, layers, precision = quantized.spec, quantized.layers, quantized.precision
    t_in, t_hidden, t_weight = C_TYPES[precision]
    size = {"int8_t": 1, "uint8_t": 1, "int16_t": 2, "uint16_t": 2}
    stack_bytes = size[t_in] * spec.n_inputs + size[t_hidden] * sum(spec.hidden)
    if spec.hidden:  # the accumulators, the nonzero inputs' indices, a group's pointers and values
        stack_bytes += 4 * max((*spec.hidden[1:], spec.nu)) + 4 * max(spec.hidden) + 8 * min(_INT_GROUP, max(spec.hidden))
    n_weights = sum(layer.weight.size + layer.bias.size for layer in layers)
    header = _header(
        spec, units, weights_sha256, training_data, precision=precision,
        network=f"relu hidden layers, {precision} weights ({n_weights:,} parameters), int32 accumulation",
        formula=[" * Post-training quantized (see ampc.export.quantized and manifest.json): the state is scaled",
                 " * and rounded to integers, each layer multiplies and adds in integers with 32-bit accumulators",
                 " * (no overflow for any input, by construction), requantised by a fixed-point multiplier and",
                 " * shift, and the output is scaled back to float and saturated to the control bounds.",
                 " * Compile without FMA contraction (-std=c99 or -ffp-contract=off) for bit-exact results."]
        if not spec.np else
                [" * Post-training quantized (see ampc.export.quantized and manifest.json): the state and the",
                 " * parameters are scaled (with the training box and the parameter ranges) and rounded to",
                 " * integers, each layer multiplies and adds in integers with 32-bit accumulators (no overflow",
                 " * for any input, by construction), requantised by a fixed-point multiplier and shift, and the",
                 " * output is scaled back to float and saturated to the control bounds.",
                 " * Compile without FMA contraction (-std=c99 or -ffp-contract=off) for bit-exact results."],
        stack_bytes=stack_bytes, link="nothing: the code needs no library (no libm)")
    src = [f"/* ampc_policy.c: generated by ampc {ampc.__version__} ({precision}) from policy.safetensors sha256",
           f" * {weights_sha256}; see ampc_policy.h. */",
           '#include "ampc_policy.h"', "", "#include <stdint.h>", "#include <string.h>",
           "#if defined(__ARM_FEATURE_DSP) /* Cortex-M4 / M7 / M33: dual 16-bit multiply-accumulate (SMLAD) */",
           "#include <arm_acle.h>", "#endif", "",
           *_interface_tables(spec), "",
           "/* Input: v = (x - centre) * gain, clamped to the input levels and rounded; output:",
           " * u = centre + float(acc) * gain, saturated to the bounds (float32). */"]
    src += _vector_tables(spec, lambda name: getattr(quantized, name), ("state_centre", "input_gain"),
                          ("control_centre", "output_gain", "control_low", "control_high"),
                          ("param_centre", "param_gain"))
    for k, layer in enumerate(layers):
        n_out, n_in = layer.weight.shape
        if k == 0:
            layout, shape, values = "w[i][j] multiplies input j into output i (output-major)", (n_out, n_in), layer.weight
        else:
            layout, shape, values = "w[j][i] multiplies input j into output i (input-major)", (n_in, n_out), layer.weight.T
        src += ["", f"/* layer {k}: {n_in} -> {n_out}; {layout};",
                f" * weight scale {layer.weight_scale:.9g}, input scale {layer.input_scale:.9g}, "
                f"|partial sums| <= {layer.accumulator_bound}. */",
                f"static const {t_weight} ampc_w{k}[{shape[0]}][{shape[1]}] = {{\n    {_ints(values)}}};",
                f"static const int32_t ampc_b{k}[{n_out}] = {{\n    {_ints(layer.bias)}}};"]
    src += ["",
            "/* clamp((acc * multiplier + 2^(shift-1)) >> shift, 0, levels): requantisation to the next",
            " * layer's scale with one rounding (half up), and the ReLU. */",
            "static int32_t ampc_requantize(int32_t acc, int32_t multiplier, int shift, int32_t levels)",
            "{",
            "    const int64_t v = ((int64_t)acc * multiplier + ((int64_t)1 << (shift - 1))) >> shift;",
            "    return (int32_t)(v < 0 ? 0 : v > levels ? levels : v);",
            "}"]
    body = [f"    {t_in} h0[{spec.n_inputs}];"]
    body += [f"    {t_hidden} h{k + 1}[{w}];" for k, w in enumerate(spec.hidden)]
    a0 = f"{float(layers[0].input_levels):.1f}f"
    used: set[str] = set()
    helpers: dict[tuple[int, int], None] = {}
    widest = max((layer.weight.shape[0] for layer in layers[1:]), default=0)
    if len(layers) > 1:
        group = min(_INT_GROUP, max(layer.weight.shape[1] for layer in layers[1:]))
        body += [f"    int32_t accs[{widest}];", f"    int nz[{max(spec.hidden)}], n, g;",
                 f"    const {t_weight} *w[{group}];", f"    int32_t x[{group}];"]
    body += ["    int32_t acc;", "    int i, j;", "",
             "    for (i = 0; i < AMPC_NX; ++i) {",
             "        if (state[i] != state[i]) { /* a NaN state gives NaN controls */",
             "            for (j = 0; j < AMPC_NU; ++j) control[j] = state[i];",
             "            return;",
             "        }",
             "    }"]
    if spec.np:
        body += ["    for (i = 0; i < AMPC_NP; ++i) {",
                 "        if (param[i] != param[i]) { /* a NaN parameter gives NaN controls */",
                 "            for (j = 0; j < AMPC_NU; ++j) control[j] = param[i];",
                 "            return;",
                 "        }",
                 "    }"]
    body += ["    /* quantize the state: scale, clamp to the input levels, round half away from zero */",
             f"    for (i = 0; i < {spec.nx}; ++i) {{",
             "        float v = (state[i] - ampc_state_centre[i]) * ampc_input_gain[i];",
             f"        v = v > {a0} ? {a0} : (v < -{a0} ? -{a0} : v);",
             f"        h0[i] = ({t_in})(int32_t)(v >= 0.0f ? v + 0.5f : v - 0.5f);",
             "    }"]
    if spec.np:
        body += ["    /* the parameters after the states, scaled with their ranges, clamped and rounded alike */",
                 f"    for (i = 0; i < {spec.np}; ++i) {{",
                 "        float v = (param[i] - ampc_param_centre[i]) * ampc_param_gain[i];",
                 f"        v = v > {a0} ? {a0} : (v < -{a0} ? -{a0} : v);",
                 f"        h0[{spec.nx} + i] = ({t_in})(int32_t)(v >= 0.0f ? v + 0.5f : v - 0.5f);",
                 "    }"]
    for k, layer in enumerate(layers):
        n_out, n_in = layer.weight.shape
        last = k + 1 == len(layers)
        body.append(f"    /* layer {k}: {n_in} -> {n_out} */")
        if k == 0:
            dot = _DOT_NAME[(precision, True)]
            used.add(dot)
            body += [f"    for (i = 0; i < {n_out}; ++i) {{",
                     f"        acc = {dot}(ampc_w{k}[i], h{k}, {n_in}, ampc_b{k}[i]);"]
        else:
            group = min(_INT_GROUP, n_in)
            helpers[(group, n_out)] = None
            body += [f"    for (i = 0; i < {n_out}; ++i) accs[i] = ampc_b{k}[i];",
                     "    n = 0;  /* the nonzero inputs, compacted without branches; zeros add nothing */",
                     f"    for (j = 0; j < {n_in}; ++j) {{ nz[n] = j; n += h{k}[j] != 0; }}",
                     f"    for (j = 0; j < n; j += {group}) {{",
                     f"        for (g = 0; g < {group}; ++g) {{",
                     "            const int in = j + g < n;",
                     f"            w[g] = ampc_w{k}[in ? nz[j + g] : 0];",
                     f"            x[g] = in ? h{k}[nz[j + g]] : 0;",
                     "        }",
                     f"        ampc_iaxpy{group}_{n_out}(accs, w, x);",
                     "    }",
                     f"    for (i = 0; i < {n_out}; ++i) {{",
                     "        acc = accs[i];"]
        if not last:
            body.append(f"        h{k + 1}[i] = ({t_hidden})ampc_requantize(acc, {layer.multiplier}, {layer.shift}, "
                        f"{layer.output_levels});")
        else:
            body += ["        {",
                     "            float u = ampc_control_centre[i] + (float)acc * ampc_output_gain[i];",
                     "            u = u < ampc_control_low[i] ? ampc_control_low[i] : u;",
                     "            control[i] = u > ampc_control_high[i] ? ampc_control_high[i] : u;",
                     "        }"]
        body.append("    }")
    for name in sorted(used):
        src += ["", *_DOT_C[name]]
    if helpers:
        src += ["", "#if defined(__GNUC__)", "#define AMPC_NOINLINE __attribute__((noinline))", "#else",
                "#define AMPC_NOINLINE", "#endif"]
    for group, n_out in helpers:
        src += ["", *_int_helper(group, n_out, t_weight)]
    src += ["", _signature(spec), "{", *body, "}", ""]
    return CExport(header=header, source="\n".join(src), needs_libm=False, stack_bytes=stack_bytes)


def _int_helper(group: int, n_out: int, t_weight: str) -> list[str]:
    """C of ``acc[0..n_out) += sum_g w[g][i] * x[g]`` in int32, one pass over the accumulators per group.

    Every intermediate is a sum of a subset of the layer's products (plus the bias), so it stays
    within the layer's proven bound, whatever the order.
    """
    terms = " + ".join(f"w{g}[i] * x{g}" for g in range(group))
    locals_ = [*(f"    const {t_weight} *const w{g} = w[{g}];" for g in range(group)),
               *(f"    const int32_t x{g} = x[{g}];" for g in range(group))]
    return _axpy(f"ampc_iaxpy{group}_{n_out}", "int32_t", t_weight, "int32_t", group, n_out, locals_, terms,
                 ", in int32")
