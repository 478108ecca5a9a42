"""Typed settings: env parsing, refused placeholder secrets, secrets never described."""

from __future__ import annotations

import pytest
from koopline.service.settings import ServiceSettings
from pydantic import ValidationError

GOOD = "tok-0123456789abcdef"


def test_env_tokens_are_comma_separated(monkeypatch):
    monkeypatch.setenv("KOOPLINE_API_TOKENS", f"{GOOD}, {GOOD}-second ,")
    monkeypatch.setenv("KOOPLINE_HTTP_PORT", "9001")
    monkeypatch.setenv("KOOPLINE_LINES", "a,b")
    s = ServiceSettings()
    assert s.api_token_values() == [GOOD, f"{GOOD}-second"]
    assert s.http_port == 9001 and s.lines == ["a", "b"]


@pytest.mark.parametrize("token", ["changeme", "secret", "CHANGEME-please-1234", "short-tok"])
def test_placeholder_or_short_tokens_refused(monkeypatch, token):
    monkeypatch.setenv("KOOPLINE_API_TOKENS", token)
    with pytest.raises(ValidationError, match="KOOPLINE_API_TOKENS"):
        ServiceSettings()


def test_auth_needs_tokens_unless_off(monkeypatch):
    monkeypatch.delenv("KOOPLINE_API_TOKENS", raising=False)
    with pytest.raises(ValidationError, match="KOOPLINE_AUTH=off"):
        ServiceSettings()
    assert ServiceSettings(auth="off").auth == "off"


def test_admin_token_must_differ_and_not_be_placeholder():
    with pytest.raises(ValidationError, match="must differ"):
        ServiceSettings(api_tokens=[GOOD], admin_token=GOOD)
    with pytest.raises(ValidationError, match="placeholder"):
        ServiceSettings(api_tokens=[GOOD], admin_token="password")


def test_describe_hides_secrets():
    s = ServiceSettings(api_tokens=[GOOD], admin_token=GOOD + "-admin",
                        redis_url="redis://user:hunter2-secret@redis:6379/0")
    text = repr(s.describe()) + repr(s)
    assert GOOD not in text and "hunter2" not in repr(s.describe())
    assert s.describe()["redis_url"] == "redis://user:***@redis:6379/0"
    assert s.describe()["api_tokens"] == "1 token(s)"


def test_flags_override_env_and_bad_values_name_the_field(monkeypatch):
    monkeypatch.setenv("KOOPLINE_HTTP_PORT", "9001")
    assert ServiceSettings(auth="off", http_port=9002).http_port == 9002
    with pytest.raises(ValidationError, match="state_backend"):
        ServiceSettings(auth="off", state_backend="sqlite")
