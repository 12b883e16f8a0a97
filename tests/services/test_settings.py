"""The one settings object: HVWATCH_* environment variables, comma lists, validation."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from services.settings import Settings, SettingsError, load_settings


def test_reads_prefixed_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HVWATCH_REDIS_URL", "redis://example:6380/2")
    monkeypatch.setenv("HVWATCH_CAV_TOKENS", "a, b,,c ")
    monkeypatch.setenv("HVWATCH_SUBSCRIBER_TOKENS", "s1")
    monkeypatch.setenv("HVWATCH_PARTITIONS", "32")
    monkeypatch.setenv("HVWATCH_MAX_CLOCK_SKEW_S", "0")
    monkeypatch.setenv("HVWATCH_PREDICTOR", "cv")
    monkeypatch.setenv("REDIS_URL", "redis://not-ours:1/0")  # no prefix: ignored
    s = Settings()
    assert s.redis_url == "redis://example:6380/2"
    assert s.cav_tokens == ("a", "b", "c") and s.cav_token_set == frozenset({"a", "b", "c"})
    assert s.subscriber_tokens == ("s1",)
    assert s.partitions == 32 and s.max_clock_skew_s == 0 and s.predictor == "cv"


def test_defaults_are_usable(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(__import__("os").environ):
        if name.startswith("HVWATCH_"):
            monkeypatch.delenv(name)
    s = Settings()
    assert s.redis_url == "" and s.cav_tokens == () and s.partitions >= 1
    assert s.obs_ttl_s > 3.2  # a window of 3 s + 0.2 s must outlive its TTL
    assert 0 < s.alpha < 1 and s.detector in ("cusum", "mcusum", "glrt")


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("HVWATCH_PARTITIONS", "0"),
        ("HVWATCH_ALPHA", "1.5"),
        ("HVWATCH_PREDICTOR", "lstm"),
        ("HVWATCH_NOISE_LEVEL", "7"),
        ("HVWATCH_MAX_BODY_BYTES", "10"),
        ("HVWATCH_REGION_DEG", "-1"),
        ("HVWATCH_REGION_DEG", "0.07"),  # 360 / 0.07 tiles would not meet at the antimeridian
        ("HVWATCH_REDIS_URL", "garbage"),  # was a redis-py traceback in the worker, uvicorn's in the API
        ("HVWATCH_REDIS_URL", "http://127.0.0.1:6379"),
        # found by an audit: accepted, then the worker's redis-py traceback or a 500 at every request
        ("HVWATCH_REDIS_URL", "redis://[bad"),
        ("HVWATCH_REDIS_URL", "redis://127.0.0.1:abc/0"),
        ("HVWATCH_OBS_TTL_S", "inf"),  # int(inf * 1000) in every POST
        ("HVWATCH_REDIS_POOL_WAIT_S", "inf"),
    ],
)
def test_bad_values_name_the_field(monkeypatch: pytest.MonkeyPatch, name: str, value: str) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError) as info:
        Settings()
    assert name.removeprefix("HVWATCH_").lower() in str(info.value)


def test_a_command_with_a_bad_variable_names_it_and_exits_2(monkeypatch: pytest.MonkeyPatch, capsys,
                                                            fresh_settings) -> None:
    from services.cli import main

    monkeypatch.setenv("HVWATCH_PARTITIONS", "abc")
    monkeypatch.setenv("HVWATCH_ALPHA", "3")
    assert main(["worker"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hvwatch worker: error: HVWATCH_PARTITIONS: ") and "'abc'" in err
    assert "HVWATCH_ALPHA: " in err and "Traceback" not in err


def test_a_bad_secret_variable_is_named_but_not_echoed(monkeypatch: pytest.MonkeyPatch) -> None:
    """A Redis URL may carry a password: the error names the variable, not its value."""
    from services.settings import SettingsError, load_settings

    monkeypatch.setenv("HVWATCH_REDIS_URL", "http://admin:S3cretPw@redis.internal:6379/0")
    with pytest.raises(SettingsError) as info:
        load_settings()
    assert "HVWATCH_REDIS_URL" in str(info.value) and "S3cretPw" not in str(info.value)


def test_cav_tokens_may_be_bound_to_cav_ids(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HVWATCH_CAV_TOKENS", "tokA@cav-1|cav-2, tokB@fleet-a/*|cav@home, tokC,tokD@*")
    s = Settings()
    assert s.cav_token_set == frozenset({"tokA", "tokB", "tokC", "tokD"})  # the bare tokens
    ids = s.cav_token_ids
    assert ids["tokC"] is None  # bare: any cav_id
    assert ids["tokA"].allows("cav-1") and ids["tokA"].allows("cav-2")
    assert not ids["tokA"].allows("cav-10") and not ids["tokA"].allows("cav-")
    # an '@' after the first belongs to a cav_id
    assert ids["tokB"].allows("fleet-a/7") and ids["tokB"].allows("cav@home")
    assert not ids["tokB"].allows("fleet-a") and not ids["tokB"].allows("fleet-b/7")
    assert ids["tokD"].allows("anything")  # tok@* is the bare tok
    assert Settings(cav_tokens=("t@cav-1", "t@cav-1")).cav_token_ids["t"].allows("cav-1")  # same twice: fine


SECRET = "Xq7Zk2secretTok"


@pytest.mark.parametrize(
    "value",
    [
        f"{SECRET}@",  # '@' with no cav_id
        f"{SECRET}@cav-1||cav-2",
        f"{SECRET}@cav-*-1",  # '*' only ends a prefix
        f"{SECRET}@cav-1**",
        f"{SECRET}@{'c' * 65}",  # longer than any cav_id
        "@cav-1",  # no token
        f"{SECRET} @cav-1",
        f"ok,{SECRET}@cav-1;other-{SECRET}@cav 2",  # a wrong separator: the next token among the cav_ids
        f"{SECRET}@cav-1,{SECRET}@cav-2",  # one token, two bindings
    ],
)
def test_a_bad_cav_token_binding_is_named_but_not_echoed(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    from services.settings import SettingsError, load_settings

    monkeypatch.setenv("HVWATCH_CAV_TOKENS", value)
    with pytest.raises(SettingsError) as info:
        load_settings()
    message = str(info.value)
    assert message.startswith("HVWATCH_CAV_TOKENS: ") and "entry " in message, message
    assert SECRET not in message and "cav 2" not in message and "cav-*-1" not in message, message
    with pytest.raises(ValidationError) as raw:  # a bare Settings() (a traceback) does not echo it either
        Settings()
    assert "cav_tokens" in str(raw.value) and SECRET not in str(raw.value)


def test_repr_and_str_show_no_secret() -> None:
    s = Settings(
        redis_url="redis://admin:UrlPw9sec@redis.internal:6379/0",
        cav_tokens=("cavTok1sec@cav-1", "cavTok2sec"),
        subscriber_tokens=("subTok1sec",),
        partitions=7,
    )
    for shown in (repr(s), str(s), f"{s!r}", f"{s}"):
        assert "partitions=7" in shown  # the other settings are still shown
        for secret in ("UrlPw9sec", "redis.internal", "cavTok1sec", "cavTok2sec", "subTok1sec"):
            assert secret not in shown, shown
    assert s.redis_url.startswith("redis://admin:") and s.cav_token_set == {"cavTok1sec", "cavTok2sec"}


def test_a_copy_with_other_tokens_reads_its_own_tokens() -> None:
    """The parsed token list is cached by the list itself, never on the instance: a copy made with
    other tokens (pydantic copies an instance's __dict__) must not keep the original's."""
    s = Settings(cav_tokens=("a", "b@cav-1"))
    copy = s.model_copy(update={"cav_tokens": ("z@cav-9",)})
    assert s.cav_token_set == {"a", "b"} and copy.cav_token_set == {"z"}
    assert copy.cav_token_ids["z"].allows("cav-9") and not copy.cav_token_ids["z"].allows("cav-1")


def test_every_setting_is_described_and_shown_without_its_secrets(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], fresh_settings
) -> None:
    """`hvwatch settings`: one reference for operators, made from the settings object itself, so it
    cannot drift from the code; a secret's value is never printed, only whether it is set."""
    from services.cli import main
    from services.settings import Settings, describe, get_settings

    assert [n for n, f in Settings.model_fields.items() if not f.description] == []
    monkeypatch.setenv("HVWATCH_CAV_TOKENS", "very-secret-token")
    monkeypatch.setenv("HVWATCH_REDIS_URL", "redis://:hunter2@127.0.0.1:6379/0")
    monkeypatch.setenv("HVWATCH_ALPHA", "0.01")
    monkeypatch.delenv("HVWATCH_SUBSCRIBER_TOKENS", raising=False)
    rows = {r["variable"]: r for r in describe(get_settings(), {"HVWATCH_ALPHA": "0.01"})}
    assert main(["settings"]) == 0
    text = capsys.readouterr().out
    assert main(["settings", "--markdown"]) == 0
    table = capsys.readouterr().out
    assert set(rows) == {f"HVWATCH_{n.upper()}" for n in Settings.model_fields}
    assert rows["HVWATCH_ALPHA"]["value"] == "0.01" and rows["HVWATCH_ALPHA"]["source"] == "environment"
    assert rows["HVWATCH_CAV_TOKENS"]["value"] == "<set>"
    assert rows["HVWATCH_SUBSCRIBER_TOKENS"]["value"] == "<unset>"
    for out in (text, table):
        assert "very-secret-token" not in out and "hunter2" not in out
        assert all(variable in out for variable in rows)
    assert table.count("\n") == len(rows) + 2


@pytest.mark.parametrize("url", ["redis://:Zq9/ss@db.example:6379/0", "redis://:abc#def@db:6379/0",
                                 "redis://user:s3cr?et@h:6379"])
def test_an_unparsable_redis_url_never_shows_its_password(url: str) -> None:
    """Found by a review: the parser's message quoted a password's first characters as the "port"."""
    from services.settings import SettingsError, load_settings

    with pytest.raises(SettingsError) as info:
        load_settings(redis_url=url)
    text = str(info.value)
    assert text.startswith("HVWATCH_REDIS_URL: ") and "percent-encoded" in text
    assert not any(part in text for part in ("Zq9", "abc", "s3cr")), text


@pytest.mark.parametrize("rate", ["5e-324", "0.001", "-1"])
def test_a_rate_limit_no_cav_can_live_with_is_refused_naming_it(rate: str, monkeypatch) -> None:
    """Found by the review: 5e-324 made a refused CAV's Retry-After infinite (a 500 from ceil)."""
    from services.settings import Settings, SettingsError, load_settings

    monkeypatch.setenv("HVWATCH_CAV_MAX_MESSAGES_PER_S", rate)
    with pytest.raises(SettingsError, match="HVWATCH_CAV_MAX_MESSAGES_PER_S"):
        load_settings()
    assert Settings(cav_max_messages_per_s=0.02).cav_max_messages_per_s == 0.02


def test_the_default_lane_width_is_the_built_in_scenarios() -> None:
    """A pydantic default spells its value: it must stay `loadtest.scenarios.LANE_WIDTH_M`, the width
    the shipped predictors were trained on."""
    from loadtest.scenarios import LANE_WIDTH_M

    assert Settings.model_fields["lane_width_m"].default == LANE_WIDTH_M


def test_the_replay_guards_must_outlive_the_clock_skew() -> None:
    with pytest.raises(SettingsError, match="HVWATCH_REPLAY_TTL_S: .*max_clock_skew_s"):
        load_settings(max_clock_skew_s=60.0, replay_ttl_s=30.0)
    with pytest.raises(SettingsError, match=r"HVWATCH_REPLAY_TTL_S: .*\(61 s\)"):  # ahead counts too
        load_settings(max_clock_skew_s=60.0, max_clock_ahead_s=1.0, replay_ttl_s=60.5)
    assert load_settings(max_clock_skew_s=0.0, replay_ttl_s=30.0).replay_ttl_s == 30.0  # skew off: no bound


def test_unknown_hvwatch_variables_are_named(capsys: pytest.CaptureFixture[str], monkeypatch) -> None:
    """A typo (HVWATCH_CAV_TOKEN for HVWATCH_CAV_TOKENS) was ignored without a word."""
    from services.settings import _print_settings, describe, unknown_variables

    environ = {"HVWATCH_CAV_TOKEN": "x", "HVWATCH_ALPHA": "0.01", "PATH": "/bin",
               "HVWATCH_LOADTEST_CAV_TOKEN": "t"}  # docker-compose's load test reads that one
    assert unknown_variables(environ) == ["HVWATCH_CAV_TOKEN"]
    monkeypatch.setenv("HVWATCH_CAV_TOKEN", "x")
    _print_settings(describe(load_settings(), environ), markdown=False)
    assert "HVWATCH_CAV_TOKEN: not a setting (a typo?); ignored" in capsys.readouterr().out
    _print_settings(describe(load_settings(), {}), markdown=True)
    assert "| `HVWATCH_REDIS_URL` | - |" in capsys.readouterr().out  # an empty default: no `` cell


def test_the_redis_timeout_stays_above_the_blocking_reads() -> None:
    """A worker's idle read blocks worker_block_ms: at or over the socket timeout every one would fail
    as Redis away."""
    assert Settings(redis_timeout_s=2.0, worker_block_ms=1999).worker_block_ms == 1999
    with pytest.raises(ValidationError, match="must be below redis_timeout_s"):
        Settings(redis_timeout_s=2.0, worker_block_ms=2000)
    with pytest.raises(ValidationError, match="redis_timeout_s"):
        Settings(redis_timeout_s=1.0)  # the alarm feed blocks 1 s


def test_every_redis_client_has_the_timeout() -> None:
    from services import redis_client

    settings = Settings(redis_url="redis://127.0.0.1:1/0", redis_timeout_s=7.0)
    sync = redis_client.sync_client(settings)
    assert sync.connection_pool.connection_kwargs["socket_timeout"] == 7.0
    assert redis_client.async_client(settings).connection_pool.connection_kwargs["socket_timeout"] == 7.0
