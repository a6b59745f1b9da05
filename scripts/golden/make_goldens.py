#!/usr/bin/env python3
"""Golden files for the LLM side, produced by llama.cpp (PyPI `llama-cpp-python`) on the same GGUF.

Writes, under model/testdata/golden/ (or --out):
  tokens.json   token ids of >= 500 strings (hand-written + seeded random), from llama.cpp's
                tokenizer: Llama.tokenize(text_bytes, add_bos=False, special=True).
  forward.json  for each prompt: its token ids, llama.cpp's teacher-forced next-token argmax at every
                position (with the top-1/top-2 logit margin), and the per-token final hidden states.

What "hidden state" means here: a context created with embedding=True and pooling_type=NONE returns,
through llama_get_embeddings, one n_embd vector per input token taken from llama.cpp's `t_embd`
graph output, which for llama models is the output of the final RMSNorm (`result_norm`), i.e. the
vector the LM head multiplies. The Rust test checks this claim: our LM head applied to these vectors
must reproduce llama.cpp's argmax. Vectors are stored as little-endian float16, base64, row-major
(n_tokens, n_embd); cosine in the tests is over full vectors.

Deterministic and rerunnable:  pip install llama-cpp-python numpy
  python3 scripts/golden/make_goldens.py [--model PATH] [--out DIR] [--threads N]
"""

import argparse
import base64
import hashlib
import json
import os
import random
import sys

import numpy as np
import llama_cpp
from llama_cpp import Llama

SEED = 20241213
N_RANDOM_STRINGS = 460
MODEL_FILE = "SmolLM2-135M-Instruct.Q4_1.gguf"

# Hand-written cases: each a behaviour the smollm pre-tokenizer must get right.
HAND_WRITTEN = [
    "",
    " ",
    "  ",
    "\n",
    "\r\n",
    "\t",
    "Hello world",
    " Hello world",
    "Hello  world",
    "Hello\n\nworld",
    "line one\r\nline two\r\n",
    "1234567890",
    "3.14159 and 2,718",
    "\n 123 ",
    "x=12;y=-3.5e-7",
    "The year 2024 had 366 days.",
    "Turn left in 12.3 meters. . ",
    "go straight in 0.0 meters. ",
    "naïve café résumé Ångström",
    "Привет, мир!",
    "こんにちは世界",
    "中文分词测试",
    "مرحبا بالعالم",
    "😀😃😄 👍🏽 👨‍👩‍👧‍👦 🇩🇪",
    "emoji🙂inside",
    "tabs\tand\t\tspaces   mixed \t ",
    "trailing spaces    ",
    "    leading spaces",
    "def f(x):\n    return x ** 2  # square\n",
    "fn main() { println!(\"{}\", 1 + 2); }",
    "for (int i = 0; i < n; ++i) { a[i] = b[i] * 3; }",
    "<|im_start|>user\nHello<|im_end|>\n",
    "<|im_start|>system\nYou are a driver.<|im_end|>\n<|im_start|>user\nEnvironment: <map>\n<|im_end|>\n<|im_start|>assistant\n",
    "<|endoftext|>",
    "text<|endoftext|>more",
    "<|im_start|><|im_end|>",
    "< |im_start| >",
    "<map></map>",
    "a\u00a0b\u2009c\u3000d",
    "zero\u200bwidth",
    "ALL CAPS SHOUTING",
    "MiXeD cAsE",
    "don't won't it's we're I'm you've they'd",
    "https://example.com/path?q=1&r=two#frag",
    "user@example.org",
    "$100.00 (50%) #tag @name ~/dir/*.rs",
    "!!!???...",
    "---===+++",
    "a" * 64,
    "ab" * 40,
    " " * 17 + "x",
    "\n" * 5,
    "\r\n" * 3 + "end",
]

PROMPTS = [
    # ChatML prompts close to what the daemon will send.
    ("chatml_drive",
     "<|im_start|>system\nYou are the driver of an autonomous car. You receive information about the "
     "ego car, other road users and the map.<|im_end|>\n<|im_start|>user\nEnvironment: the road ahead "
     "is clear, a cyclist is 12 meters to the right.\nNavigation instructions: go straight in 35.2 "
     "meters. turn left in 12.0 meters.\nPredict the future actions of the ego car.<|im_end|>\n"
     "<|im_start|>assistant\n"),
    ("chatml_capital",
     "<|im_start|>user\nWhat is the capital of France? Answer in one sentence.<|im_end|>\n"
     "<|im_start|>assistant\nThe capital of France is Paris.<|im_end|>\n"),
    ("chatml_stop",
     "<|im_start|>system\nYou are a careful driving assistant.<|im_end|>\n<|im_start|>user\n"
     "The operator says: stop. The traffic light ahead is red and a pedestrian is crossing at the "
     "zebra. What should the car do next, and why?<|im_end|>\n<|im_start|>assistant\n"),
    ("plain_story",
     "Once upon a time, in a small village by the sea, there lived an old fisherman who went out "
     "every morning before sunrise. One day he caught a fish that could speak, and it said:"),
    ("code",
     "def fibonacci(n):\n    \"\"\"Return the n-th Fibonacci number.\"\"\"\n    a, b = 0, 1\n"
     "    for _ in range(n):\n        a, b = b, a + b\n    return a\n\nprint(fibonacci(10))\n"),
    ("numbers_unicode",
     "Temperatures in Zürich: 21.5°C on Monday, 19.0°C on Tuesday, 23.25°C on Wednesday. "
     "東京 is 9,600 km away; ☀️ tomorrow."),
]

# Character pools for the random strings.
POOLS = {
    "ascii": [chr(c) for c in range(0x20, 0x7f)],
    "digits": list("0123456789"),
    "space": [" ", "  ", "\t", "\n", "\r\n", "\n\n", "   "],
    "latin": list("àáâäæçèéêëìíîïñòóôöøùúûüýÿßÀÉÖÜŒœ"),
    "greek_cyr": list("αβγδεζηθλμπσφψωΑΒΓΔЖЗИЙКЛМНОПРСТУФХЦЧШЩЫЭЮЯжзийклмн"),
    "cjk": list("的一是不了人我在有他这中大来上国个到说们为子和你地出道也时年東京日本語中文测试"),
    "emoji": ["😀", "😂", "🚗", "🚦", "🛑", "👍", "👍🏽", "❤️", "🇫🇷", "👨‍👩‍👧", "✨", "🙂"],
    "symbols": list("!@#$%^&*()[]{}<>?/\\|`~+=-_:;\"',.…–—“”‘’«»€£¥°±×÷"),
    "special": ["<|im_start|>", "<|im_end|>", "<|endoftext|>", "<repo_name>", "<file_sep>"],
}
WORDS = ["the", "car", "turns", "left", "right", "in", "meters", "stop", "go", "straight",
         "Lane", "change", "traffic", "light", "RED", "pedestrian", "ego", "speed", "km/h",
         "Hello", "world", "fn", "let", "mut", "return", "None", "True", "x", "y", "θ"]


def random_string(rng: random.Random) -> str:
    """A string mixing words, numbers, whitespace runs and characters from a few pools."""
    parts = []
    for _ in range(rng.randint(1, 12)):
        kind = rng.random()
        if kind < 0.30:
            parts.append(rng.choice(WORDS))
        elif kind < 0.45:
            parts.append(str(rng.choice([rng.randint(0, 99), rng.randint(0, 10**6),
                                          round(rng.uniform(-100, 100), rng.randint(1, 3))])))
        elif kind < 0.60:
            parts.append(rng.choice(POOLS["space"]))
        elif kind < 0.66:
            parts.append(rng.choice(POOLS["special"]))
        else:
            pool = POOLS[rng.choice(["ascii", "digits", "latin", "greek_cyr", "cjk", "emoji",
                                     "symbols"])]
            parts.append("".join(rng.choice(pool) for _ in range(rng.randint(1, 6))))
    sep = rng.choice(["", " ", " ", " ", "\n"])
    return sep.join(parts)


def f16_b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype="<f2").tobytes()).decode("ascii")


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def main() -> int:
    default_dir = os.environ.get("ASYNCDRIVER_MODEL_DIR",
                                 os.path.expanduser("~/.cache/asyncdriver/models"))
    default_model = os.environ.get("ASYNCDRIVER_MODEL", os.path.join(default_dir, MODEL_FILE))
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=default_model)
    ap.add_argument("--out", default=os.path.join(repo, "model", "testdata", "golden"))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if not os.path.isfile(args.model):
        print(f"model {args.model} not found: run scripts/fetch-model.sh", file=sys.stderr)
        return 1
    os.makedirs(args.out, exist_ok=True)

    common = dict(model_path=args.model, n_ctx=512, n_batch=512, n_ubatch=512,
                  n_threads=args.threads, n_threads_batch=args.threads, verbose=False)
    llm = Llama(logits_all=True, **common)
    emb = Llama(embedding=True, logits_all=True,
                pooling_type=llama_cpp.LLAMA_POOLING_TYPE_NONE, **common)
    source = {
        "producer": "scripts/golden/make_goldens.py",
        "llama_cpp_python": llama_cpp.__version__,
        "model_file": os.path.basename(args.model),
        "model_sha256": sha256(args.model),
        "threads": args.threads,
        "kv_cache_type": "llama.cpp default (f16)",
    }

    # --- tokenizer goldens ---
    rng = random.Random(SEED)
    strings, seen = [], set()
    for s in HAND_WRITTEN + [random_string(rng) for _ in range(N_RANDOM_STRINGS)]:
        if s not in seen:
            seen.add(s)
            strings.append(s)
    cases = [{"text": s, "ids": llm.tokenize(s.encode("utf-8"), add_bos=False, special=True)}
             for s in strings]
    with open(os.path.join(args.out, "tokens.json"), "w", encoding="utf-8") as f:
        json.dump({"source": source, "call": "Llama.tokenize(text.encode(), add_bos=False, "
                   "special=True)", "cases": cases}, f, ensure_ascii=False, indent=0)
        f.write("\n")

    # --- forward goldens ---
    n_embd = emb.n_embd()
    prompts = []
    for name, text in PROMPTS:
        ids = llm.tokenize(text.encode("utf-8"), add_bos=False, special=True)
        llm.reset()
        llm.eval(ids)
        scores = np.array(llm.scores[: len(ids)], dtype=np.float32)
        top2 = np.argsort(-scores, axis=1)[:, :2]
        argmax = top2[:, 0]
        margin = scores[np.arange(len(ids)), top2[:, 0]] - scores[np.arange(len(ids)), top2[:, 1]]

        emb.reset()
        emb.eval(ids)
        ptr = llama_cpp.llama_get_embeddings(emb._ctx.ctx)
        hidden = np.ctypeslib.as_array(ptr, shape=(len(ids) * n_embd,)).reshape(len(ids), n_embd)
        hidden = np.array(hidden, dtype=np.float32)
        prompts.append({
            "name": name,
            "text": text,
            "ids": ids,
            "argmax": [int(a) for a in argmax],
            "top2_margin": [round(float(m), 4) for m in margin],
            "hidden_f16_b64": f16_b64(hidden),
            "hidden_norm": [round(float(n), 4) for n in np.linalg.norm(hidden, axis=1)],
        })
        print(f"{name}: {len(ids)} tokens, |h| mean {np.linalg.norm(hidden, axis=1).mean():.2f}",
              file=sys.stderr)
    with open(os.path.join(args.out, "forward.json"), "w", encoding="utf-8") as f:
        json.dump({"source": source, "n_embd": n_embd,
                   "hidden": "llama_get_embeddings with embedding=True, pooling NONE: per-token "
                             "output of the final RMSNorm; float16 little-endian, row-major "
                             "(n_tokens, n_embd), base64",
                   "argmax": "teacher-forced: argmax of the logits at position i predicts token i+1",
                   "prompts": prompts}, f, ensure_ascii=False, indent=1)
        f.write("\n")
    print(f"wrote {len(cases)} tokenizer cases and {len(prompts)} prompts to {args.out}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
