#!/usr/bin/env python3
"""llama.cpp baseline for model/benches/feature.rs: cold prefill and warm refresh on the same GGUF.

Reads one JSON object on stdin:
  {"model": PATH, "threads": N, "ids": [token ids], "prefix_len": P, "warmups": W, "runs": R}
and prints one JSON object on stdout:
  {"version": ..., "cold_ms": [...], "warm_ms": [...]}

cold: reset, then eval all ids from an empty KV cache.
warm: llama.cpp's own prefix reuse: the first P ids are evaluated once; each run sets the context
      back to P tokens (Llama.eval removes every KV entry at or after n_tokens) and evaluates only
      ids[P:]. Both use one sequence, batch = the whole prompt, f16 KV cache (the defaults), and
      compute logits for the last token only (logits_all=False).

Needs llama-cpp-python (it compiles llama.cpp from source):  pip install llama-cpp-python
"""

import json
import sys
import time

import llama_cpp
from llama_cpp import Llama


def main():
    req = json.load(sys.stdin)
    ids = [int(i) for i in req["ids"]]
    p = int(req["prefix_len"])
    threads = int(req["threads"])
    warmups, runs = int(req.get("warmups", 1)), int(req.get("runs", 5))
    n = len(ids)
    llm = Llama(model_path=req["model"], n_ctx=max(512, n + 16), n_batch=max(512, n), n_ubatch=max(512, n),
                n_threads=threads, n_threads_batch=threads, logits_all=False, verbose=False)
    cold = []
    for i in range(warmups + runs):
        llm.reset()
        t = time.perf_counter()
        llm.eval(ids)
        if i >= warmups:
            cold.append((time.perf_counter() - t) * 1e3)
    llm.reset()
    llm.eval(ids[:p])
    warm = []
    for i in range(warmups + runs):
        llm.n_tokens = p
        t = time.perf_counter()
        llm.eval(ids[p:])
        if i >= warmups:
            warm.append((time.perf_counter() - t) * 1e3)
    json.dump({"version": llama_cpp.__version__, "cold_ms": cold, "warm_ms": warm}, sys.stdout)


if __name__ == "__main__":
    main()
