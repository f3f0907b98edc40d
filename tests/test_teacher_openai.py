"""The openai teacher backend against a local fault-injecting OpenAI-protocol server.

Covers: every injected fault recovered by retries; Retry-After honoured; giving up after
max_retries names URL and status; 401/400 fail at once with the server's message;
config from arguments and environment (a missing key is a clear error); re-ask on
malformed answers (and giving up); the answer cache (hit without network, reload from
disk, torn-line repair, rejected answers replayed); bounded concurrency; and a SIGKILLed
run resumed without asking again for anything it had cached.
"""

from __future__ import annotations

import concurrent.futures as cf
import email.utils
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from cotdrive_jax.text.answer_cache import (
    AnswerCache,
    CacheError,
    messages_hash,
    open_cache,
    read_cache_records,
)
from cotdrive_jax.text.dialogue import SectionError, correction_message
from cotdrive_jax.text.teachers import openai_chat as O
from tests.chat_server import ChatServer, Fault

REPO = Path(__file__).resolve().parents[1]
KEY = "test-key"
FAST = {"api_key": KEY, "model": "fake-model", "backoff_s": 0.005, "max_backoff_s": 0.02,
        "timeout_s": 2.0, "seed": 0}


def user(text: str) -> list[dict[str, str]]:
    return [{"role": "system", "content": "You are a driving expert."},
            {"role": "user", "content": text}]


def needs_answer_section(text: str) -> None:
    """A stand-in for the dialogue's section parser: the answer must start 'ANSWER:'."""
    if not text.startswith("ANSWER:"):
        raise ValueError("missing section ANSWER")


def sectioned(messages: list[dict]) -> str:
    return f"ANSWER: {messages[-1]['content']}"


@pytest.fixture
def server():
    with ChatServer(api_key=KEY) as s:
        yield s


# -- faults ---------------------------------------------------------------------------------
@pytest.mark.parametrize("fault", [Fault("429"), Fault("500"), Fault("503"),
                                   Fault("truncated"), Fault("badjson"),
                                   Fault("notcompletion"), Fault("disconnect")],
                         ids=lambda f: f.kind)
def test_each_fault_is_retried_and_recovered(server, fault):
    server.add_faults(fault)
    backend = O.make_openai_backend(base_url=server.url, **FAST)
    assert backend.chat(user("hello")) == "echo[2]: hello"
    assert server.requests == 2 and server.pending_faults() == 0
    assert backend.stats["retries"] == 1 and backend.stats["answers"] == 1


def test_a_stalled_answer_times_out_and_is_retried(server):
    server.add_faults(Fault("timeout", delay_s=3.0))
    backend = O.make_openai_backend(base_url=server.url, **{**FAST, "timeout_s": 0.5})
    start = time.perf_counter()
    assert backend.chat(user("hello")) == "echo[2]: hello"
    assert time.perf_counter() - start < 2.5  # gave up on the stalled one, did not wait it out
    # On a loaded machine the retry itself may time out too; what must hold is the order.
    assert server.log[0][1] == "timeout" and server.log[-1][1] == "ok"
    assert backend.stats["retries"] == server.requests - 1 >= 1


def test_several_faults_in_a_row(server):
    server.add_faults("429", "503", "truncated", "disconnect", "500")
    backend = O.make_openai_backend(base_url=server.url, **FAST)
    assert backend.chat(user("x")) == "echo[2]: x"
    assert server.requests == 6 and backend.stats["retries"] == 5


def test_retry_after_is_honoured(server):
    server.add_faults(Fault("429", retry_after="0.4"))
    backend = O.make_openai_backend(base_url=server.url, **FAST)
    start = time.perf_counter()
    backend.chat(user("wait"))
    assert 0.4 <= time.perf_counter() - start < 2.0  # backoff alone would be ~5 ms


def test_retry_after_forms():
    assert O._retry_after_s({"retry-after-ms": "250"}) == pytest.approx(0.25)
    assert O._retry_after_s({"retry-after": "3"}) == 3.0
    date = email.utils.formatdate(time.time() + 5, usegmt=True)
    assert 3.0 < O._retry_after_s({"retry-after": date}) <= 5.0
    assert O._retry_after_s({"retry-after": "soon"}) is None
    assert O._retry_after_s({}) is None


def test_backoff_grows_is_capped_and_seedable():
    config = O.resolve_config(base_url="http://127.0.0.1:1/v1", api_key=KEY, backoff_s=1.0,
                              max_backoff_s=8.0, seed=3)
    a, b = O.OpenAIChatBackend(config), O.OpenAIChatBackend(config)
    delays = [a._delay_s(i, None) for i in range(6)]
    assert delays == [b._delay_s(i, None) for i in range(6)]  # same seed, same jitter
    for i, d in enumerate(delays):
        cap = min(8.0, 2.0 ** i)
        assert cap / 2 <= d <= cap


def test_gives_up_after_max_retries_naming_url_and_status(server):
    server.add_faults(*["503"] * 5)
    backend = O.make_openai_backend(base_url=server.url, **{**FAST, "max_retries": 2})
    with pytest.raises(O.OpenAIRequestError, match=r"failed after 3 attempt") as info:
        backend.chat(user("x"))
    assert server.url + "/chat/completions" in str(info.value) and "HTTP 503" in str(info.value)
    assert info.value.status == 503 and server.requests == 3


def test_connection_refused_is_retried_then_named():
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    url = f"http://127.0.0.1:{port}/v1"
    backend = O.make_openai_backend(base_url=url, **{**FAST, "max_retries": 1})
    with pytest.raises(O.OpenAIRequestError, match="connection failed") as info:
        backend.chat(user("x"))
    assert url in str(info.value) and backend.stats["requests"] == 2


def test_bad_key_fails_at_once_with_the_servers_message(server):
    backend = O.make_openai_backend(base_url=server.url, **{**FAST, "api_key": "wrong"})
    with pytest.raises(O.OpenAIRequestError, match="HTTP 401: Incorrect API key") as info:
        backend.chat(user("x"))
    assert info.value.status == 401 and server.requests == 1
    assert "wrong" not in repr(backend)  # the key never lands in a log


def test_bad_request_fails_at_once(server):
    server.add_faults("400")
    backend = O.make_openai_backend(base_url=server.url, **FAST)
    with pytest.raises(O.OpenAIRequestError, match="HTTP 400: injected fault 400"):
        backend.chat(user("x"))
    assert server.requests == 1


# -- configuration ---------------------------------------------------------------------------
def test_missing_api_key_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with pytest.raises(O.OpenAIConfigError, match="OPENAI_API_KEY"):
        O.make_openai_backend(base_url="http://127.0.0.1:1/v1")
    with pytest.raises(O.OpenAIConfigError, match="OPENAI_API_KEY=local"):
        O.make_openai_backend(api_key="  ")
    with pytest.raises(O.OpenAIConfigError, match="OPENAI_API_KEY"):
        O.make_openai_teacher()  # before anything else is built


def test_config_from_environment(server, monkeypatch):
    monkeypatch.setenv("OPENAI_BASE_URL", server.url)
    monkeypatch.setenv("OPENAI_MODEL", "env-model")
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    backend = O.make_openai_backend(temperature=0.3, max_tokens=77)
    assert backend.name == "openai:env-model"
    assert "env-model" in backend.version and "temperature=0.3" in backend.version
    assert backend.chat(user("hi")) == "echo[2]: hi"
    body = server.bodies[-1]
    assert (body["model"], body["temperature"], body["max_tokens"]) == ("env-model", 0.3, 77)
    assert body["messages"] == user("hi")


def test_defaults_and_bad_values(monkeypatch):
    for name in ("OPENAI_BASE_URL", "OPENAI_MODEL"):
        monkeypatch.delenv(name, raising=False)
    backend = O.make_openai_backend(api_key="k")
    assert backend.config.url == "https://api.openai.com/v1/chat/completions"
    assert backend.name == "openai:gpt-4-turbo"
    full = O.make_openai_backend(api_key="k", base_url="http://h:1/v1/chat/completions/")
    assert full.config.url == "http://h:1/v1/chat/completions"
    with pytest.raises(O.OpenAIConfigError, match="OPENAI_BASE_URL"):
        O.make_openai_backend(api_key="k", base_url="ftp://h/v1")
    with pytest.raises(O.OpenAIConfigError, match="timeout_s"):
        O.make_openai_backend(api_key="k", timeout_s=0)
    with pytest.raises(O.OpenAIConfigError, match="max_in_flight"):
        O.make_openai_backend(api_key="k", max_in_flight=0)


def test_bad_messages_name_the_field(server):
    backend = O.make_openai_backend(base_url=server.url, **FAST)
    with pytest.raises(ValueError, match="empty"):
        backend.chat([])
    with pytest.raises(ValueError, match=r"messages\[1\]\.role"):
        backend.chat([{"role": "user", "content": "a"}, {"role": "robot", "content": "b"}])
    with pytest.raises(ValueError, match=r"messages\[0\]\.content"):
        backend.chat([{"role": "user", "content": None}])
    assert server.requests == 0


# -- malformed answers -------------------------------------------------------------------------
def test_malformed_answer_is_shown_back_and_asked_again():
    with ChatServer(api_key=KEY, responder=sectioned, faults=["malformed"]) as server:
        backend = O.make_openai_backend(base_url=server.url, **FAST)
        answer = backend.chat(user("go"), validate=needs_answer_section)
    correction = correction_message(ValueError("missing section ANSWER"))
    assert answer == "ANSWER: " + correction["content"]  # the model saw the correction last
    second = server.bodies[1]["messages"]
    assert second[:2] == user("go")
    assert second[2] == {"role": "assistant", "content": server.malformed_text}
    assert second[3] == correction and "missing section ANSWER" in correction["content"]
    assert backend.stats["reasks"] == 1 and server.requests == 2


def test_malformed_every_time_gives_up_after_max_reasks():
    with ChatServer(api_key=KEY, faults=["malformed"] * 5) as server:
        backend = O.make_openai_backend(base_url=server.url, **{**FAST, "max_reasks": 2})
        with pytest.raises(SectionError, match="rejected 3 times.*missing section ANSWER"):
            backend.chat(user("go"), validate=needs_answer_section)
    assert server.requests == 3
    assert [len(b["messages"]) for b in server.bodies] == [2, 4, 6]  # one conversation


# -- cache ------------------------------------------------------------------------------------
def test_cache_hit_makes_no_request_and_survives_reload(server, tmp_path):
    path = tmp_path / "answers.jsonl"
    backend = O.make_openai_backend(base_url=server.url, cache_path=path, **FAST)
    assert backend.chat(user("a")) == backend.chat(user("a")) == "echo[2]: a"
    assert server.requests == 1 and backend.stats["cache_hits"] == 1
    (record,) = read_cache_records(path)
    assert set(record) == {"key", "model", "messages_hash", "answer", "created"}
    assert record["messages_hash"] == messages_hash(user("a"))
    assert record["model"] == "fake-model" and record["answer"] == "echo[2]: a"
    backend.cache.close()
    reloaded = O.make_openai_backend(base_url=server.url, cache_path=path, **FAST)
    assert reloaded.cache is not backend.cache  # read back from disk
    assert reloaded.chat(user("a")) == "echo[2]: a" and server.requests == 1
    other = O.make_openai_backend(base_url=server.url, cache_path=path,
                                  **{**FAST, "temperature": 0.7})
    other.chat(user("a"))  # other sampling settings: another key, a real request
    assert server.requests == 2 and len(read_cache_records(path)) == 2
    other.cache.close()


def test_rejected_answers_are_recorded_and_replayed_from_cache(tmp_path):
    path = tmp_path / "answers.jsonl"
    with ChatServer(api_key=KEY, responder=sectioned, faults=["malformed"]) as server:
        first = O.make_openai_backend(base_url=server.url, cache_path=path, **FAST)
        good = first.chat(user("go"), validate=needs_answer_section)
        first.cache.close()
        assert len(read_cache_records(path)) == 2  # the bad answer and the good one
        again = O.make_openai_backend(base_url=server.url, cache_path=path, **FAST)
        assert again.chat(user("go"), validate=needs_answer_section) == good
        assert again.chat(user("go")) == server.malformed_text  # no validate: as cached
        again.cache.close()
    assert server.requests == 2  # the replay asked nothing
    assert again.stats == {**again.stats, "cache_hits": 3, "reasks": 1, "requests": 0}


def _record_line(key: str, answer: str) -> str:
    return json.dumps({"key": key, "model": "m", "messages_hash": "h", "answer": answer,
                       "created": 0.0}) + "\n"


def test_torn_last_line_is_dropped_and_repaired(tmp_path):
    path = tmp_path / "c.jsonl"
    whole = _record_line("k1", "one") + _record_line("k2", "two")
    path.write_text(whole + _record_line("k3", "three")[:25])
    with pytest.warns(UserWarning, match="torn last line 3"):
        cache = AnswerCache(path)
    assert len(cache) == 2 and cache.get("k2") == "two" and "k3" not in cache
    assert path.read_text() == whole and cache.repaired_bytes == 25
    cache.put("k3", model="m", messages_hash="h", answer="three")
    cache.close()
    assert [r["key"] for r in read_cache_records(path)] == ["k1", "k2", "k3"]


def test_whole_record_missing_only_its_newline_is_kept(tmp_path):
    path = tmp_path / "c.jsonl"
    path.write_text(_record_line("k1", "one") + _record_line("k2", "two").rstrip("\n"))
    with AnswerCache(path) as cache:
        assert cache.get("k2") == "two"
        cache.put("k3", model="m", messages_hash="h", answer="three")
    assert len(read_cache_records(path)) == 3


def test_garbled_inner_line_and_second_writer_are_errors(tmp_path):
    path = tmp_path / "c.jsonl"
    path.write_text(_record_line("k1", "one") + "not json\n" + _record_line("k2", "two"))
    with pytest.raises(CacheError, match=r"c\.jsonl: line 2 is not JSON"):
        AnswerCache(path)
    path.write_text(_record_line("k1", "one") + '{"key": "k2"}\n')
    with pytest.raises(CacheError, match=r"line 2 lacks field"):
        AnswerCache(path)
    path.write_text(_record_line("k1", "one"))
    held = open_cache(path)
    assert open_cache(path) is held  # one instance per file in a process
    with pytest.raises(CacheError, match="in use by another writer"):
        AnswerCache(path)
    held.close()
    with AnswerCache(path) as cache:  # released: opens again
        assert cache.get("k1") == "one"
    with pytest.raises(CacheError, match="is a directory"):
        AnswerCache(tmp_path)


# -- concurrency ------------------------------------------------------------------------------
def test_requests_in_flight_are_bounded():
    with ChatServer(api_key=KEY, delay_s=0.08) as server:
        backend = O.make_openai_backend(base_url=server.url, max_in_flight=3, **FAST)
        prompts = [user(f"p{i}") for i in range(12)]
        with cf.ThreadPoolExecutor(8) as pool:
            answers = list(pool.map(backend.chat, prompts))
    assert answers == [f"echo[2]: p{i}" for i in range(12)]
    assert 2 <= server.max_in_flight <= 3  # concurrent, and never more than allowed


# -- kill and resume --------------------------------------------------------------------------
CLIENT = textwrap.dedent("""
    import concurrent.futures as cf, sys
    from cotdrive_jax.text.teachers.openai_chat import make_openai_backend
    backend = make_openai_backend(base_url=sys.argv[1], api_key="test-key", model="m",
                                  cache_path=sys.argv[2], max_in_flight=4, backoff_s=0.01)
    prompts = [[{"role": "user", "content": f"prompt {i}"}] for i in range(30)]
    with cf.ThreadPoolExecutor(4) as pool:
        list(pool.map(backend.chat, prompts))
    print("finished")
""")


def test_killed_run_resumes_without_asking_again(tmp_path):
    path = tmp_path / "answers.jsonl"
    prompts = [[{"role": "user", "content": f"prompt {i}"}] for i in range(30)]
    with ChatServer(api_key=KEY, delay_s=0.1) as server:
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        proc = subprocess.Popen([sys.executable, "-c", CLIENT, server.url, str(path)],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and proc.poll() is None:
            if path.exists() and path.read_bytes().count(b"\n") >= 8:
                break
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == -signal.SIGKILL, err.decode()[-2000:]
        before = read_cache_records(path)
        assert 8 <= len(before) < 30  # killed mid-run, with answers on disk
        cached = {r["messages_hash"] for r in before}
        answered_before = dict(server.answered)
        # A kill can land mid-write; add a torn line so the repair path always runs.
        with path.open("a") as f:
            f.write('{"key": "torn-by-kill", "model": "m", "answ')
        with pytest.warns(UserWarning, match="torn last line"):
            backend = O.make_openai_backend(base_url=server.url, api_key=KEY, model="m",
                                            cache_path=path, max_in_flight=4, backoff_s=0.01)
        with cf.ThreadPoolExecutor(4) as pool:
            answers = list(pool.map(backend.chat, prompts))
        backend.cache.close()
    assert answers == [f"echo[1]: prompt {i}" for i in range(30)]
    hashes = [messages_hash(p) for p in prompts]
    for h in cached:  # nothing already on disk was asked for again
        assert server.answered[h] == answered_before[h] == 1
    assert backend.stats["cache_hits"] == len(cached)
    assert backend.stats["answers"] == 30 - len(cached)
    after = read_cache_records(path)  # the whole file parses: the torn line is gone
    assert len(after) == 30 and {r["messages_hash"] for r in after} == set(hashes)
    assert all(server.answered[h] in (1, 2) for h in hashes)  # 2: in flight at the kill


def test_server_runs_as_a_script():
    proc = subprocess.Popen([sys.executable, str(REPO / "tests" / "chat_server.py"),
                             "--port", "0", "--key", "k", "--fault", "503"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("listening on http://127.0.0.1:"), proc.stderr.read()
        url = line.split()[-1]
        backend = O.make_openai_backend(base_url=url, **{**FAST, "api_key": "k"})
        assert backend.chat(user("cli")) == "echo[2]: cli" and backend.stats["retries"] == 1
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0 and "served 2 requests" in err


# -- the whole dialogue through ChatTeacher -----------------------------------------------------
def test_chat_teacher_runs_the_dialogue_against_the_server(tmp_path):
    from cotdrive_jax.data.tasks import get_task
    from cotdrive_jax.text import dialogue
    from cotdrive_jax.text.facts import scene_facts
    from cotdrive_jax.text.teachers import ChatTeacher, Teacher, get_teacher
    from cotdrive_jax.text.teachers.analytic import AnalyticTeacher
    from cotdrive_jax.text.teachers.analytic_answers import answers
    from cotdrive_jax.text.teachers.analytic_reasoning import reason, reason_direct
    from tests import text_scenes as ts

    task = get_task("highway")
    facts = [scene_facts(make(task), task) for make in
             (ts.cut_in, ts.empty_highway, ts.lane_change_left, ts.lane_change_right,
              ts.braking_behind_slow_leader)]
    # The fake model answers like the analytic teacher: it finds the scene by its first
    # user turn and answers the step that the conversation has reached.
    scripted = {}
    for f in facts:
        replies = answers(f, reason(f))
        scripted[dialogue.step_message(dialogue.STEPS[0], f)["content"]] = [
            replies[s] for s in dialogue.STEPS]
        scripted[dialogue.step_message(dialogue.DIRECT, f)["content"]] = [
            answers(f, reason_direct(f))[dialogue.DIRECT]]
    correction = dialogue.prompts().correction.template.split("$error")[0]

    def responder(messages):
        steps = [m for m in messages if m["role"] == "user"
                 and not m["content"].startswith(correction)]
        return scripted[steps[0]["content"]][len(steps) - 1]

    path = tmp_path / "answers.jsonl"
    options = {**FAST, "cache_path": path}
    with ChatServer(api_key=KEY, responder=responder, delay_s=0.02,
                    faults=["malformed", "503", "429"]) as server:
        options["base_url"] = server.url
        teacher = get_teacher("openai", max_concurrency=2, **options)
        assert isinstance(teacher, ChatTeacher) and isinstance(teacher, Teacher)
        got = dict(teacher.annotate_many(facts))
        direct = dict(teacher.annotate_many(facts[:2], cot=False))
        teacher.backend.cache.close()
        requests = server.requests
        again = get_teacher("openai", max_concurrency=2, **options)  # reloads the cache
        replay = dict(again.annotate_many(facts))
        again.backend.cache.close()
    reference = AnalyticTeacher()
    assert sorted(got) == list(range(len(facts)))
    for i, f in enumerate(facts):
        want = reference.annotate(f)
        assert got[i].annotation == want.annotation and got[i].answers == want.answers
        assert got[i].teacher == "openai:fake-model" and got[i].cot
        assert got[i].version == teacher.version and dialogue.PROMPT_VERSION in got[i].version
        assert [m["role"] for m in got[i].messages] == ["system"] + ["user", "assistant"] * 4
        assert replay[i].annotation == want.annotation
    for i in direct:
        assert direct[i].annotation == reference.annotate(facts[i], cot=False).annotation
        assert not direct[i].cot and len(direct[i].messages) == 3
    # 4 turns x 5 scenes + 2 single turns, one re-ask of the malformed answer, 2 retries.
    assert requests == 4 * 5 + 2 + 1 + 2 and teacher.backend.stats["reasks"] == 1
    assert server.requests == requests  # the replay was served from the cache alone
    assert again.backend.stats["cache_hits"] == 4 * 5 + 1  # the rejected answer replayed too
    assert server.max_in_flight <= 2
    # Each turn sent the whole conversation so far: 2, 4, 6, 8 messages (+2 for a re-ask).
    sizes = sorted(len(b["messages"]) for b in server.bodies)
    assert sizes.count(2) >= 5 + 2 and max(sizes) <= 10
