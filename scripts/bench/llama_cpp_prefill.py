#!/usr/bin/env python3
"""llama.cpp baseline for model/benches/feature.rs: timed prefills on the same GGUF, on request.

A worker that the bench keeps running beside its own measurements, so that the two alternate run
by run and share whatever the machine is doing at that moment. One JSON object per line on stdin,
one answer per line on stdout:

  {"op": "load", "model": PATH, "threads": N, "n_ctx": C}
      -> {"version": ..., "system_info": "CPU : ... | AVX2 = 1 | ..."}
  {"op": "cold", "ids": [token ids]}
      -> {"ms": t}   reset, then eval all ids from an empty KV cache
  {"op": "prefix", "ids": [token ids]}
      -> {"ms": t}   reset, then eval the prefix once (not a measurement)
  {"op": "warm", "prefix_len": P, "ids": [suffix ids]}
      -> {"ms": t}   llama.cpp's own prefix reuse: the context is set back to the P cached tokens
                     (Llama.eval removes every KV entry at or after n_tokens) and only the suffix
                     is evaluated

One sequence, batch = the whole prompt, f16 KV cache (the defaults), logits for the last token only
(logits_all=False). An error answers {"error": "..."}.

Needs llama-cpp-python (it compiles llama.cpp from source):  pip install llama-cpp-python
"""

import json
import sys
import time

import llama_cpp
from llama_cpp import Llama


def answer(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def main():
    llm = None
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            req = json.loads(line)
            op = req["op"]
            if op == "load":
                n_ctx = int(req.get("n_ctx", 512))
                llm = Llama(model_path=req["model"], n_ctx=n_ctx, n_batch=n_ctx, n_ubatch=n_ctx,
                            n_threads=int(req["threads"]), n_threads_batch=int(req["threads"]),
                            logits_all=False, verbose=False)
                info = llama_cpp.llama_print_system_info().decode(errors="replace").strip()
                answer({"version": llama_cpp.__version__, "system_info": info})
            elif llm is None:
                answer({"error": "load first"})
            elif op in ("cold", "prefix"):
                ids = [int(i) for i in req["ids"]]
                llm.reset()
                t = time.perf_counter()
                llm.eval(ids)
                answer({"ms": (time.perf_counter() - t) * 1e3})
            elif op == "warm":
                llm.n_tokens = int(req["prefix_len"])
                ids = [int(i) for i in req["ids"]]
                t = time.perf_counter()
                llm.eval(ids)
                answer({"ms": (time.perf_counter() - t) * 1e3})
            else:
                answer({"error": f"unknown op {op!r}"})
        except Exception as e:  # noqa: BLE001 - reported to the bench, which prints it
            answer({"error": f"{type(e).__name__}: {e}"})


if __name__ == "__main__":
    main()
