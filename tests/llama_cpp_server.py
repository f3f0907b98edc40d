"""`python tests/llama_cpp_server.py ARGS`: llama-cpp-python's OpenAI-compatible server
(`python -m llama_cpp.server ARGS`), with llama.cpp's AMX weight buffers turned off where
its build uses them.

Why: on CPUs with AMX (Sapphire Rapids and later) a native llama.cpp build repacks the
weights into AMX buffers, and its first matmul there segfaults (`ggml_backend_amx_mul_mat`:
ggml-org/llama.cpp#20824; measured here with llama-cpp-python 0.3.38 and the shipped
Q4_1 GGUF, 2026-12-18). `use_extra_bufts = False` keeps the weights in the CPU buffer;
the server has no option for it, so its default model parameters are patched. Elsewhere
this is exactly `python -m llama_cpp.server`.
"""

from __future__ import annotations

import runpy
import sys

from llama_cpp import llama_cpp as lib


def amx_build() -> bool:
    return b"AMX_INT8 = 1" in lib.llama_print_system_info()


if __name__ == "__main__":
    if amx_build():
        default = lib.llama_model_default_params

        def no_extra_buffers():
            params = default()
            params.use_extra_bufts = False
            return params

        lib.llama_model_default_params = no_extra_buffers
        print("llama.cpp: AMX weight buffers off (llama.cpp#20824)", file=sys.stderr)
    sys.argv[0] = "llama_cpp.server"
    runpy.run_module("llama_cpp.server", run_name="__main__", alter_sys=True)
