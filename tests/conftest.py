"""Fixtures shared by every test folder."""
import pytest


@pytest.fixture
def shm(tmp_path, monkeypatch):
    """A private stream directory, exported to child processes through MILK_SHM_DIR."""
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    return tmp_path
