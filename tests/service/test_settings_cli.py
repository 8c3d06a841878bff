"""Settings from RECON_* variables, the cached dependency, and `recon serve` flags over them."""
from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from service import serve_command
from service.cli import main
from service.settings import Settings, get_settings


def test_settings_read_the_environment(monkeypatch, tmp_path):
    for k, v in {"RECON_DATA_DIR": str(tmp_path), "RECON_WORKERS": "3", "RECON_MAX_UPLOAD_BYTES": "1000",
                 "RECON_MAX_POINTS": "50", "RECON_MAX_RESOLUTION": "128", "RECON_MAX_RENDER_PIXELS": "4096",
                 "RECON_API_KEYS": " alpha,beta ,, gamma", "RECON_RETENTION_HOURS": "0.5"}.items():
        monkeypatch.setenv(k, v)
    s = Settings()
    assert s.data_dir == tmp_path and s.workers == 3 and s.max_upload_bytes == 1000 and s.max_points == 50
    assert s.max_resolution == 128 and s.max_render_pixels == 4096 and s.retention_hours == 0.5
    assert s.api_keys == ["alpha", "beta", "gamma"]
    assert s.db_path == tmp_path / "jobs.sqlite3"
    assert s.limits() == {"RECON_MAX_UPLOAD_BYTES": 1000, "RECON_MAX_POINTS": 50,
                          "RECON_CLUSTER_MAX_POINTS": 100_000_000, "RECON_MAX_RESOLUTION": 128,
                          "RECON_MAX_RENDER_PIXELS": 4096}


def test_defaults_are_the_embedded_set_up(monkeypatch):
    for k in ("RECON_DATA_DIR", "RECON_WORKERS", "RECON_API_KEYS"):
        monkeypatch.delenv(k, raising=False)
    s = Settings()
    assert s.data_dir == Path("data") and s.workers == 1 and s.api_keys == []
    assert s.start_method == "forkserver"


@pytest.mark.parametrize("name, value, word", [("RECON_WORKERS", "0", "workers"),
                                               ("RECON_MAX_RESOLUTION", "8", "max_resolution"),
                                               ("RECON_START_METHOD", "thread", "start_method"),
                                               ("RECON_MAX_POINTS", "many", "max_points")])
def test_bad_settings_are_refused_naming_them(monkeypatch, name, value, word):
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError, match=word):
        Settings()


def test_get_settings_is_cached(monkeypatch):
    get_settings.cache_clear()
    try:
        assert get_settings() is get_settings()
    finally:
        get_settings.cache_clear()


def test_an_override_of_get_settings_is_what_the_app_uses(make_settings):
    from fastapi.testclient import TestClient

    from service.main import create_app

    s = make_settings(max_points=7)
    app = create_app()
    app.dependency_overrides[get_settings] = lambda: s
    with TestClient(app) as c:
        assert c.get("/v1/capabilities").json()["limits"]["RECON_MAX_POINTS"] == 7
        assert app.state.service.settings is s


def test_serve_flags_override_the_environment(monkeypatch, tmp_path):
    seen = {}

    def fake_run(app, **kw):
        seen.update(app=app, **kw)
        seen["settings"] = Settings()

    import uvicorn

    monkeypatch.setattr(uvicorn, "run", fake_run)
    monkeypatch.setenv("RECON_WORKERS", "5")
    monkeypatch.setenv("RECON_DATA_DIR", "/nonexistent")
    assert main(["serve", "--port", "8123", "--host", "0.0.0.0", "--data-dir", str(tmp_path), "--workers", "2"]) == 0
    assert seen["app"] == "service.main:create_app" and seen["factory"] is True
    assert (seen["host"], seen["port"]) == ("0.0.0.0", 8123)
    assert seen["settings"].workers == 2 and seen["settings"].data_dir == tmp_path


def test_serve_defaults_and_bad_flags(monkeypatch, capsys):
    seen = {}
    import uvicorn

    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.update(kw))
    monkeypatch.delenv("RECON_WORKERS", raising=False)
    assert main(["serve"]) == 0
    assert (seen["host"], seen["port"]) == ("127.0.0.1", 8000)
    assert main(["serve", "--workers", "0"]) == 2
    assert "--workers must be >= 1, got 0" in capsys.readouterr().err
    assert main(["serve", "--port", "70000"]) == 2
    assert "--port must be in 1..65535" in capsys.readouterr().err


def test_serve_is_registered_by_the_service_cli():
    import argparse

    sub = argparse.ArgumentParser().add_subparsers()
    serve_command.register(sub)
    assert "serve" in sub.choices
    with pytest.raises(SystemExit):
        main(["serve", "--help"])
