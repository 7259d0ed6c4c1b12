"""Every S2DHAND_* name the docs give is read by the one settings object (service.config):
set it, build Settings, find the value in its part (the service's own, .jobs or .alarm)."""

import re
import typing
from pathlib import Path

import pytest
from pydantic import SecretStr
from pydantic_settings import BaseSettings

from service.config import Settings

ROOT = Path(__file__).resolve().parents[2]
DOCS = ("docs/service.md", "docs/jobs.md", "README.md")
NOT_THE_SERVICE = {"S2DHAND_URL"}  # the client's (clients/cli.py), not a setting of the service


def documented() -> list[str]:
    names = set()
    for doc in DOCS:
        names |= set(re.findall(r"\bS2DHAND_[A-Z0-9_]*[A-Z0-9]\b", (ROOT / doc).read_text()))
    return sorted(names - NOT_THE_SERVICE)


def env_names() -> dict[str, tuple[str | None, str]]:
    """Each env name the settings read -> (its part, None for the service's own; its field)."""
    out = {}
    parts = {None: Settings, **{n: f.annotation for n, f in Settings.model_fields.items()
                                if isinstance(f.annotation, type) and issubclass(f.annotation, BaseSettings)}}
    for part, cls in parts.items():
        prefix = cls.model_config["env_prefix"].upper()
        for name in cls.model_fields:
            if part is None and name in parts:
                continue
            out[prefix + name.upper()] = (part, name)
    return out


def sample(annotation, default):
    """A value of the field's type other than its default, and its text for the environment."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)] or [annotation]
    kind = args[0]
    if kind is bool:
        return (not default), str(not default).lower()
    if kind is int:
        return (default or 1) + 3, str((default or 1) + 3)
    if kind is float:
        return (default or 1.0) * 1.5 + 1.0, repr((default or 1.0) * 1.5 + 1.0)
    if kind is Path:
        return Path("/tmp/s2dhand-settings-test"), "/tmp/s2dhand-settings-test"
    if kind is SecretStr:
        return "a-token", "a-token"
    return "queue", "queue"  # str: runner's second value; host, log level, address take any text


def test_the_docs_name_the_settings():
    names = documented()
    assert len(names) > 30, names
    unknown = sorted(set(names) - set(env_names()) - {"S2DHAND_"})
    assert not unknown, f"documented but read by no setting: {unknown}"
    undocumented = sorted(set(env_names()) - set(names))
    assert not undocumented, f"settings docs/service.md does not list: {undocumented}"


@pytest.mark.parametrize("env", [n for n in documented() if n != "S2DHAND_"])
def test_each_documented_name_is_read(env, monkeypatch):
    part, name = env_names()[env]
    cls = Settings if part is None else Settings.model_fields[part].annotation
    field = cls.model_fields[name]
    want, text = sample(field.annotation, field.default)
    monkeypatch.setenv(env, text)
    settings = Settings()
    got = getattr(settings if part is None else getattr(settings, part), name)
    if isinstance(got, SecretStr):
        got = got.get_secret_value()
    assert got == want, f"{env}={text} read as {got!r}"
