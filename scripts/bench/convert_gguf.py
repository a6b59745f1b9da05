#!/usr/bin/env python3
"""GGUF conversions of one model for the feature bench's llama.cpp columns.

Writes F32, F16, BF16 and Q8_0 copies of a GGUF next to it (or into --out-dir), named
<stem>.<TYPE>.gguf with the source's quantization suffix dropped, through llama.cpp's own
quantizer (`llama_model_quantize`, the function behind its `llama-quantize` tool) with
requantization allowed: the source's blocks are dequantized and written in the target type, so
every file holds the same weights up to the target's rounding. Existing files are kept unless
--force is given. Prints one path per line.

  python3 scripts/bench/convert_gguf.py [GGUF] [--types F32,F16,BF16,Q8_0] [--out-dir DIR] [--force]

GGUF defaults to the default model in ${ASYNCDRIVER_MODEL_DIR:-~/.cache/asyncdriver/models}.
Needs llama-cpp-python (the same build the bench uses; PYTHONPATH may point at it).
"""

import argparse
import os
import re
import sys

import llama_cpp

# llama.cpp's `llama_ftype` values for the whole-file target types.
FTYPES = {
    "F32": llama_cpp.LLAMA_FTYPE_ALL_F32,
    "F16": llama_cpp.LLAMA_FTYPE_MOSTLY_F16,
    "BF16": llama_cpp.LLAMA_FTYPE_MOSTLY_BF16,
    "Q8_0": llama_cpp.LLAMA_FTYPE_MOSTLY_Q8_0,
}
DEFAULT_MODEL = "SmolLM2-135M-Instruct.Q4_1.gguf"


def default_model():
    cache = os.environ.get("ASYNCDRIVER_MODEL_DIR", os.path.expanduser("~/.cache/asyncdriver/models"))
    return os.path.join(cache, DEFAULT_MODEL)


def target_path(source, out_dir, type_name):
    stem = os.path.basename(source)
    stem = re.sub(r"\.gguf$", "", stem, flags=re.IGNORECASE)
    # Drop a trailing quantization tag such as .Q4_1 / -Q8_0 / .F16.
    stem = re.sub(r"[.-](Q\d+(_[0-9A-Z]+)*|F16|F32|BF16)$", "", stem, flags=re.IGNORECASE)
    return os.path.join(out_dir, f"{stem}.{type_name}.gguf")


def convert(source, target, type_name, threads):
    params = llama_cpp.llama_model_quantize_default_params()
    params.ftype = FTYPES[type_name]
    params.allow_requantize = True
    params.nthread = threads
    tmp = target + ".partial"
    rc = llama_cpp.llama_model_quantize(source.encode(), tmp.encode(), params)
    if rc != 0:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise RuntimeError(f"llama_model_quantize({type_name}) returned {rc}")
    os.replace(tmp, target)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("gguf", nargs="?", default=default_model())
    ap.add_argument("--types", default="F32,F16,BF16,Q8_0")
    ap.add_argument("--out-dir", default=None)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()
    if not os.path.isfile(args.gguf):
        sys.exit(f"convert_gguf: {args.gguf} not found (scripts/fetch-model.sh fetches the default model)")
    out_dir = args.out_dir or os.path.dirname(os.path.abspath(args.gguf))
    os.makedirs(out_dir, exist_ok=True)
    for type_name in [t.strip().upper() for t in args.types.split(",") if t.strip()]:
        if type_name not in FTYPES:
            sys.exit(f"convert_gguf: unknown type {type_name} (known: {', '.join(FTYPES)})")
        target = target_path(args.gguf, out_dir, type_name)
        if args.force or not os.path.isfile(target):
            convert(args.gguf, target, type_name, args.threads)
        print(target)


if __name__ == "__main__":
    main()
