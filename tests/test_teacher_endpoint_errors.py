"""An openai teacher endpoint that cannot be reached or refuses: one line, exit 3, no
traceback; a never-reached endpoint is given up on quickly; extra_body (e.g. a llama.cpp
grammar) reaches the server and keys the cache; the annotation grammar's shape."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from cotdrive_jax.text import build_dataset as bd
from cotdrive_jax.text import dialogue
from cotdrive_jax.text.grammar import annotation_gbnf
from cotdrive_jax.text.teachers import openai_chat as O
from tests.chat_server import ChatServer
from tests.window_fixtures import small_task, write_prepared

REPO = Path(__file__).resolve().parents[1]
FAST = {"api_key": "k", "model": "m", "backoff_s": 0.005, "max_backoff_s": 0.02,
        "timeout_s": 2.0, "seed": 0}


def free_port() -> int:
    with socket.socket() as sock:  # bound, then closed: nobody listens there
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Canned:
    """A server answering every POST with `status` and an OpenAI error body (or, for
    200, a completion), recording the request bodies; `stall_s` delays each answer."""

    def __init__(self, status: int = 200, message: str = "", stall_s: float = 0.0):
        self.status, self.message, self.stall_s, self.bodies = status, message, stall_s, []
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep test output clean
                pass

            def do_POST(self):  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                owner.bodies.append(body)
                time.sleep(owner.stall_s)
                payload = ({"choices": [{"message": {"role": "assistant",
                                                     "content": "ok"}}]}
                           if owner.status == 200 else
                           {"error": {"message": owner.message, "type": "x"}})
                data = json.dumps(payload).encode()
                try:
                    self.send_response(owner.status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except OSError:  # the client gave up (timeout)
                    pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self):
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def msgs(text="hi"):
    return [{"role": "user", "content": text}]


def one_line(text: str) -> str:
    assert "\n" not in text.strip(), text
    return text


# -- the backend ------------------------------------------------------------------------------
def test_never_reached_endpoint_gives_up_after_connect_retries():
    url = f"http://127.0.0.1:{free_port()}/v1"
    backend = O.make_openai_backend(base_url=url, **FAST)  # max_retries 6, connect 2
    t0 = time.perf_counter()
    with pytest.raises(O.OpenAIRequestError) as info:
        backend.chat(msgs())
    assert backend.stats["requests"] == 3 and time.perf_counter() - t0 < 5
    text = one_line(str(info.value))
    assert url + "/chat/completions" in text and "never answered" in text
    assert "check that the server is running" in text and "base_url" in text
    assert info.value.status is None and info.value.check


def test_refused_after_it_answered_is_a_restart_and_gets_every_retry():
    with ChatServer(api_key="k") as server:
        backend = O.make_openai_backend(base_url=server.url, **{**FAST, "max_retries": 4})
        assert backend.chat(msgs()).startswith("echo")
    with pytest.raises(O.OpenAIRequestError, match="failed after 5 attempt"):
        backend.chat(msgs("again"))  # the server is gone now
    assert backend.stats["requests"] == 6


@pytest.mark.parametrize("status,message,check", [
    (401, "Incorrect API key provided", "the API key (OPENAI_API_KEY"),
    (403, "not allowed\nto use this model", "the API key (OPENAI_API_KEY"),
    (404, "The model `nope` does not exist", "the model name"),
    (400, "max_tokens is too large", "the request options"),
])
def test_refusals_name_url_status_message_and_what_to_check(status, message, check):
    with Canned(status, message) as server:
        backend = O.make_openai_backend(base_url=server.url, **FAST)
        with pytest.raises(O.OpenAIRequestError) as info:
            backend.chat(msgs())
    text = one_line(str(info.value))
    assert f"{server.url}/chat/completions refused with HTTP {status}" in text
    assert " ".join(message.split()) in text and f"; check {check}" in text
    assert len(server.bodies) == 1  # refusals are not retried


def test_timeouts_end_naming_the_timeout_option():
    with Canned(200, stall_s=1.5) as server:
        backend = O.make_openai_backend(base_url=server.url, **{
            **FAST, "timeout_s": 0.3, "max_retries": 1})
        with pytest.raises(O.OpenAIRequestError) as info:
            backend.chat(msgs())
    text = one_line(str(info.value))
    assert "no answer within timeout_s=0.3" in text and "timeout_s=..." in text


def test_extra_body_reaches_the_server_and_keys_the_cache(tmp_path):
    grammar = annotation_gbnf((1, 2))
    with Canned(200) as server:
        plain = O.make_openai_backend(base_url=server.url, **FAST,
                                      cache_path=tmp_path / "a.jsonl")
        plain.chat(msgs())
        plain.cache.close()
        (tmp_path / "body.json").write_text(json.dumps({"grammar": grammar}))
        constrained = O.make_openai_backend(base_url=server.url, **FAST,
                                            cache_path=tmp_path / "a.jsonl",
                                            extra_body=f"@{tmp_path / 'body.json'}")
        constrained.chat(msgs())  # not the unconstrained answer from the cache
        assert constrained.stats["answers"] == 1 and constrained.stats["cache_hits"] == 0
    assert "grammar" not in server.bodies[0] and server.bodies[1]["grammar"] == grammar
    assert server.bodies[1]["model"] == "m" and constrained.version != plain.version
    assert ";extra=" in constrained.version and ";extra=" not in plain.version


def test_bad_extra_body_is_a_config_error(tmp_path):
    for value, match in [("[1]", "JSON object"), ("{nope", "not a JSON object"),
                         (f"@{tmp_path / 'missing.json'}", "not a JSON object"),
                         ({"model": "x"}, "may not set model")]:
        with pytest.raises(O.OpenAIConfigError, match=match):
            O.make_openai_backend(base_url="http://127.0.0.1:1/v1", **FAST, extra_body=value)


# -- the command line ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def windows(tmp_path_factory):
    return write_prepared(tmp_path_factory.mktemp("w") / "windows", small_task("highway"),
                          {"train": 2, "val": 1, "test": 2}, seed=1)


def build_args(windows, out, url, *extra):
    return ["--windows", str(windows), "--out", str(out), "--teacher", "openai",
            "--split", "test", "--limit", "1", "--no-cot", "--no-progress",
            "--option", f"base_url={url}", "--option", "api_key=k", "--option", "model=m",
            "--option", "backoff_s=0.01", *extra]


def test_cli_unreachable_endpoint_is_one_line_exit_3_no_traceback(windows, tmp_path):
    url = f"http://127.0.0.1:{free_port()}/v1"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "cotdrive_jax.text.build_dataset",
                           *build_args(windows, tmp_path / "text", url)],
                          capture_output=True, text=True, env=env, cwd=REPO, timeout=120)
    seconds = time.perf_counter() - t0
    assert proc.returncode == 3, proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, proc.stderr
    assert errors[0].startswith(f"error: POST {url}/chat/completions failed after 3 attempt")
    assert "; check that the server is running" in errors[0]
    assert seconds < 60, seconds  # not the full backoff (7 attempts, ~1 min)


def test_cli_workers_each_say_it_in_one_line(windows, tmp_path):
    url = f"http://127.0.0.1:{free_port()}/v1"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "cotdrive_jax.text.build_dataset",
                           *build_args(windows, tmp_path / "text", url), "--workers", "2"],
                          capture_output=True, text=True, env=env, cwd=REPO, timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert sum(e.startswith(f"error: POST {url}/chat/completions") for e in errors) >= 1
    assert errors[-1].startswith("error: worker processes failed: ") and "(exit 3)" in \
        errors[-1], proc.stderr


@pytest.mark.parametrize("status,check", [(401, "the API key"), (404, "the model name")])
def test_cli_refusing_endpoint_exits_3(windows, tmp_path, capsys, status, check):
    with Canned(status, "refused here") as server:
        with pytest.raises(SystemExit) as info:
            bd.main(build_args(windows, tmp_path / "text", server.url))
    assert info.value.code == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"error: POST {server.url}/chat/completions refused with "
                              f"HTTP {status}: refused here; check {check}")


def test_cli_timeout_exits_3(windows, tmp_path, capsys):
    with Canned(200, stall_s=1.0) as server:
        with pytest.raises(SystemExit) as info:
            bd.main(build_args(windows, tmp_path / "text", server.url,
                               "--option", "timeout_s=0.2", "--option", "max_retries=1"))
    assert info.value.code == 3
    assert "no answer within timeout_s=0.2" in capsys.readouterr().err.splitlines()[-1]


# -- the grammar ------------------------------------------------------------------------------
def test_annotation_grammar_names_every_field_level_and_horizon():
    g = annotation_gbnf((1, 2, 3))
    for name in dialogue.ANNOTATION_FIELDS:
        assert f'"{name}: ' in g or f'"\\n" "{name}: ' in g
    assert '"1s (" num ", " num ")" "; " "2s (" num' in g and '"3s ("' in g
    assert '"low" | "medium" | "high"' in g and "root ::=" in g
    with pytest.raises(ValueError):
        annotation_gbnf(())


def test_annotation_grammar_is_accepted_by_llama_cpp():
    llama_cpp = pytest.importorskip("llama_cpp", reason="llama-cpp-python not installed")
    from cotdrive_jax.lm.gguf import shipped_smollm2_gguf

    try:
        gguf = shipped_smollm2_gguf()
    except FileNotFoundError as e:
        pytest.skip(str(e))
    llm = llama_cpp.Llama(model_path=str(gguf), vocab_only=True)  # verbose: no /dev/null leak
    vocab = llama_cpp.llama_model_get_vocab(llm._model.model)

    def parses(grammar: str) -> bool:  # llama.cpp's own GBNF parser: NULL on an error
        sampler = llama_cpp.llama_sampler_init_grammar(vocab, grammar.encode(), b"root")
        if sampler:
            llama_cpp.llama_sampler_free(sampler)
        return bool(sampler)

    assert not parses('root ::= "a" ((')  # the check can fail
    for horizons in [(1,), (1, 2, 3, 4, 5), (2, 4, 6, 8)]:
        assert parses(annotation_gbnf(horizons)), horizons
