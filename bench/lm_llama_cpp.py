"""llama.cpp peer of bench/lm_generate.py: the shipped SmolLM2 GGUF through llama-cpp-python.

    python bench/lm_llama_cpp.py PAYLOAD.json OUT.json   (lm_generate runs it, one process
                                                         per thread setting)
    python bench/lm_llama_cpp.py --smoke [--threads 2]   a quick look on synthetic prompts

The worker takes the prompts as token ids (lm_generate's SmolLM2 tokenizer; its vocabulary
is the GGUF's, token for token) and feeds them to llama.cpp as tokens: nothing is
re-tokenised. Generation is greedy (numpy argmax of the float32 logits llama.cpp returns),
through the low-level API the way llama.cpp's own `llama-batched` / `llama-parallel`
examples run many sequences: one context with n_seq_max = batch sequences, the prompts of
all rows submitted together in one `llama_batch` (each token tagged with its row's
seq_id, logits asked only at each row's last prompt token), then one `llama_decode` per
step holding the last token of every row still running; finished rows (EOS, when EOS is
on) leave the batch. Batch 1 is the same code with one sequence.

Measures, with the definitions of lm_generate.measure(): prefill_s (a 1-new-token call),
full_s (a new_tokens call), decode tokens/s = batch x (new_tokens - 1) / (full_s -
prefill_s), EOS off, prompts cut to prompt_tokens, medians of `repeats` calls after a
warm-up call; at batch 16 with the KV cache unified (all sequences in one buffer, attention
masked per sequence) and split (kv_unified off: one KV stream per sequence, llama.cpp's
default); and, when asked, the 16-annotation measure (full prompts, batch 16, <=
ann_tokens new tokens, EOS on) in the faster of the two KV layouts. n_threads and
n_threads_batch are both the thread setting; llama.cpp's log is silenced.
"""

from __future__ import annotations

import argparse
import ctypes
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

N_BATCH = 2048  # tokens per llama_decode call in the prefill (llama.cpp's default n_batch)


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _pad(n: int, to: int = 256) -> int:
    return -(-n // to) * to


class LlamaCpp:
    """The GGUF loaded once; `context(...)` makes a generation context on it."""

    def __init__(self, gguf: str | os.PathLike, threads: int):
        # why: llama_cpp loads its shared libraries only in the worker process
        import llama_cpp

        self.lib = llama_cpp
        self.threads = threads

        @llama_cpp.llama_log_callback
        def quiet(level, text, user_data):  # llama.cpp's log (model load, context info)
            pass

        self._quiet = quiet  # keep the callback alive as long as the library may call it
        llama_cpp.llama_log_set(quiet, ctypes.c_void_p(0))
        llama_cpp.llama_backend_init()
        params = llama_cpp.llama_model_default_params()
        params.n_gpu_layers = 0
        # On an AMX CPU a native build repacks the weights into AMX buffers, and its first
        # matmul there segfaults (ggml_backend_amx_mul_mat, ggml-org/llama.cpp#20824; seen
        # here with 0.3.38 and the Q4_1 GGUF): the weights stay in the CPU buffer there.
        self.amx_off = b"AMX_INT8 = 1" in llama_cpp.llama_print_system_info()
        if self.amx_off:
            params.use_extra_bufts = False
        self.model = llama_cpp.llama_model_load_from_file(str(gguf).encode(), params)
        if not self.model:
            raise RuntimeError(f"llama.cpp could not load {gguf}")
        self.vocab = llama_cpp.llama_model_get_vocab(self.model)
        self.n_vocab = llama_cpp.llama_vocab_n_tokens(self.vocab)

    def vocab_sha256(self) -> str:
        """sha256 of the token texts of every id joined by newlines: lm_generate compares
        it with its tokenizer's (the prompts are fed as ids, so the vocabularies must be
        one)."""
        texts = [self.lib.llama_vocab_get_text(self.vocab, i) for i in range(self.n_vocab)]
        return hashlib.sha256(b"\n".join(texts)).hexdigest()

    def context(self, n_seq: int, n_ctx_seq: int, *, kv_unified: bool) -> Context:
        return Context(self, n_seq, n_ctx_seq, kv_unified=kv_unified)


class Context:
    """One llama.cpp context for up to `n_seq` sequences of up to `n_ctx_seq` tokens each."""

    def __init__(self, owner: LlamaCpp, n_seq: int, n_ctx_seq: int, *, kv_unified: bool):
        lib = owner.lib
        self.lib, self.n_vocab, self.n_seq = lib, owner.n_vocab, n_seq
        p = lib.llama_context_default_params()
        p.n_ctx = n_seq * _pad(n_ctx_seq)  # unified: cells shared; split: n_ctx / n_seq each
        p.n_batch = N_BATCH
        p.n_seq_max = n_seq
        p.n_threads = p.n_threads_batch = owner.threads
        p.kv_unified = kv_unified
        p.no_perf = True
        self.params = {"n_ctx": p.n_ctx, "n_batch": p.n_batch, "n_ubatch": p.n_ubatch,
                       "n_seq_max": n_seq, "kv_unified": kv_unified,
                       "n_threads": p.n_threads, "n_threads_batch": p.n_threads_batch,
                       "flash_attn_type": p.flash_attn_type, "type_k": p.type_k,
                       "type_v": p.type_v}
        self.ctx = lib.llama_init_from_model(owner.model, p)
        if not self.ctx:
            raise RuntimeError(f"llama.cpp could not make a context {self.params}")
        self.mem = lib.llama_get_memory(self.ctx)
        self.batch = lib.llama_batch_init(N_BATCH, 0, 1)
        b = self.batch
        self.token = np.ctypeslib.as_array(b.token, shape=(N_BATCH,))
        self.pos = np.ctypeslib.as_array(b.pos, shape=(N_BATCH,))
        self.n_seq_id = np.ctypeslib.as_array(b.n_seq_id, shape=(N_BATCH,))
        self.logits = np.ctypeslib.as_array(b.logits, shape=(N_BATCH,))
        self.n_seq_id[:] = 1
        self._seq = np.full(N_BATCH, -1, np.int64)  # seq id written in slot i (cached)
        self.stats: dict[str, float] = {}  # the last generate call's prefill_s, decode_s

    def close(self) -> None:
        if self.ctx:
            self.lib.llama_batch_free(self.batch)
            self.lib.llama_free(self.ctx)
            self.ctx = None

    def _submit(self, seqs: np.ndarray, toks: np.ndarray, pos: np.ndarray,
                want: np.ndarray) -> None:
        """One llama_decode of len(seqs) tokens (token toks[i] of sequence seqs[i] at
        position pos[i]; logits kept where want[i])."""
        n = len(seqs)
        self.token[:n], self.pos[:n], self.logits[:n] = toks, pos, want
        for i in np.flatnonzero(self._seq[:n] != seqs):  # pointers: set what changed only
            self.batch.seq_id[i][0] = int(seqs[i])
        self._seq[:n] = seqs
        self.batch.n_tokens = n
        rc = self.lib.llama_decode(self.ctx, self.batch)
        if rc != 0:
            raise RuntimeError(f"llama_decode returned {rc} ({n} tokens, {self.params})")

    def _decode(self, seqs: np.ndarray, toks: np.ndarray, pos: np.ndarray,
                want: np.ndarray) -> np.ndarray:
        """`_submit`, then the argmax token of each `want` slot, in batch order."""
        self._submit(seqs, toks, pos, want)
        k = int(np.count_nonzero(want))
        if k == 0:  # a prefill chunk with no row's last prompt token
            return np.zeros(0, np.int64)
        # llama_get_logits: the outputs asked for, in batch order (it reorders them)
        out = np.ctypeslib.as_array(self.lib.llama_get_logits(self.ctx),
                                    shape=(k, self.n_vocab))
        return out.argmax(axis=1)

    def generate(self, prompts: list[list[int]], n: int, eos=()) -> list[list[int]]:
        """Greedy new tokens of each prompt, all rows batched: n tokens each, or up to and
        including the first token in `eos`."""
        if len(prompts) > self.n_seq:
            raise ValueError(f"{len(prompts)} prompts but the context holds {self.n_seq}")
        t0 = time.perf_counter()
        self.lib.llama_memory_clear(self.mem, True)
        eos = set(eos)
        rows = len(prompts)
        seqs = np.concatenate([np.full(len(p), s) for s, p in enumerate(prompts)])
        toks = np.concatenate([np.asarray(p) for p in prompts])
        pos = np.concatenate([np.arange(len(p)) for p in prompts])
        last = np.concatenate([np.arange(len(p)) == len(p) - 1 for p in prompts])
        nxt = np.zeros(rows, np.int64)
        for a in range(0, len(toks), N_BATCH):  # the prefill, N_BATCH tokens per call
            z = slice(a, a + N_BATCH)
            nxt[seqs[z][last[z]]] = self._decode(seqs[z], toks[z], pos[z], last[z])
        out = [[int(t)] for t in nxt]
        t1 = time.perf_counter()
        lengths = np.array([len(p) for p in prompts])
        active = np.array([s for s in range(rows) if out[s][0] not in eos], np.int64)
        ones = np.ones(rows, bool)
        for step in range(1, n):
            if not len(active):
                break
            k = len(active)
            got = self._decode(active, nxt[active], lengths[active] + step - 1, ones[:k])
            nxt[active] = got
            for s, t in zip(active.tolist(), got.tolist(), strict=True):
                out[s].append(t)
            if eos:
                active = active[[t not in eos for t in got.tolist()]]
        self.stats = {"prefill_s": t1 - t0, "decode_s": time.perf_counter() - t1}
        return out

    def last_logits(self, prompt: list[int]) -> np.ndarray:
        """The float32 logits after `prompt` (sequence 0)."""
        self.lib.llama_memory_clear(self.mem, True)
        n = len(prompt)
        self._submit(np.zeros(n, np.int64), np.asarray(prompt), np.arange(n),
                     np.arange(n) == n - 1)
        return np.ctypeslib.as_array(self.lib.llama_get_logits_ith(self.ctx, n - 1),
                                     shape=(self.n_vocab,)).copy()


# ------------------------------------------------------------------------------ worker
def run_job(job: dict) -> dict:
    """The measures of one thread setting (see the module docstring); JSON-ready."""
    # why: llama_cpp loads its shared libraries only in the worker process
    import llama_cpp

    # why: lm_generate's module pulls in the data pipeline; only the timed runs need its
    # measure() (the same definitions as the Flax and torch rows)
    from lm_generate import measure

    threads, ids, repeats = job["threads"], job["ids"], job["repeats"]
    new, cut_to = job["new_tokens"], job["prompt_tokens"]
    t = time.perf_counter()
    lc = LlamaCpp(job["gguf"], threads)
    res: dict = {"threads": threads, "load_s": time.perf_counter() - t,
                 "llama_cpp_python": llama_cpp.__version__,
                 "system_info": llama_cpp.llama_print_system_info().decode().strip(),
                 "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                 "amx_buffers_off": lc.amx_off,
                 "n_vocab": lc.n_vocab, "vocab_sha256": lc.vocab_sha256(),
                 "batched": "multi-sequence llama_decode (llama_batch_init, n_seq_max = "
                            "batch, one seq_id per row), greedy argmax in numpy",
                 "runs": {}}
    layouts = [("1", 1, False)] + [(f"{b} {'unified' if u else 'split'}", b, u)
                                   for b in job["batches"] if b > 1
                                   for u in job["kv_unified"]]
    for name, b, unified in layouts:
        prompts = [p[:cut_to] for p in ids[:b]]
        ctx = lc.context(b, max(map(len, prompts)) + new, kv_unified=unified)

        def run(prompts, n, ctx=ctx):
            return ctx.generate(prompts, n)

        tokens = run(prompts, new)  # warm-up
        m = measure(run, prompts, new, repeats)
        res["runs"][name] = {**m, "batch": b, "kv_unified": unified, "context": ctx.params,
                             "tokens": tokens}
        log(f"llama.cpp {threads} thread(s) batch {name}: {m['decode_tok_s']:.1f} tok/s, "
            f"prefill {m['prefill_s'] * 1e3:.0f} ms")
        ctx.close()
    if job.get("last_logits"):
        ctx = lc.context(1, cut_to + 1, kv_unified=False)
        res["last_logits"] = [ctx.last_logits(p[:cut_to]).tolist() for p in ids]
        ctx.close()
    if job.get("annotate"):
        multi = [v for v in res["runs"].values() if v["batch"] == len(ids)] or [
            v for v in res["runs"].values() if v["batch"] > 1]
        unified = min(multi, key=lambda v: v["full_s"])["kv_unified"] if multi else False
        ctx = lc.context(len(ids), max(map(len, ids)) + job["ann_tokens"],
                         kv_unified=unified)
        t = time.perf_counter()
        ann = ctx.generate(ids, job["ann_tokens"], eos=job["eos"])
        ann_s = time.perf_counter() - t
        prefill_s = ctx.stats["prefill_s"]
        res["annotate"] = {"s": ann_s, "annotations_s": len(ids) / ann_s,
                           "new_tokens": sum(map(len, ann)), "prefill_s": prefill_s,
                           "kv_unified": unified, "context": ctx.params, "tokens": ann}
        log(f"llama.cpp {threads} thread(s) annotations: {ann_s:.1f} s (prefill "
            f"{prefill_s:.1f} s, KV {'unified' if unified else 'split'})")
        ctx.close()
    return res


def worker_env(threads: int) -> dict:
    """The environment of a worker at `threads` threads: llama.cpp's CPU backend runs on
    OpenMP, so it gets the torch peer's OMP settings (docs/design.md 9.2)."""
    return {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": str(threads),
            "LLAMA_LOG_VERBOSITY": "0", "GGML_LOG_LEVEL": "0"}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("payload", nargs="?", type=Path)
    p.add_argument("out", nargs="?", type=Path)
    p.add_argument("--smoke", action="store_true",
                   help="time batch 1 and 16 on 16 synthetic 128-token prompts and print")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--new-tokens", type=int, default=32)
    args = p.parse_args(argv)
    if args.smoke:
        # why: the shipped GGUF's package is found through cotdrive_jax (no JAX import)
        from cotdrive_jax.lm.gguf import shipped_smollm2_gguf

        os.environ.update(worker_env(args.threads))  # read when libgomp loads, below
        rng = np.random.default_rng(0)
        ids = [[1, *rng.integers(200, 40000, 127).tolist()] for _ in range(16)]
        res = run_job({"gguf": str(shipped_smollm2_gguf()), "threads": args.threads,
                       "ids": ids, "repeats": 2, "new_tokens": args.new_tokens,
                       "prompt_tokens": 128, "batches": [16], "kv_unified": [True, False]})
        for name, r in res["runs"].items():
            print(f"batch {name:12s} prefill {r['prefill_s'] * 1e3:8.1f} ms  decode "
                  f"{r['decode_tok_s']:8.1f} tokens/s")
        return None
    if args.payload is None or args.out is None:
        p.error("give PAYLOAD and OUT, or --smoke")
    res = run_job(json.loads(args.payload.read_text()))
    args.out.write_text(json.dumps(res))
    return None


if __name__ == "__main__":
    main()
