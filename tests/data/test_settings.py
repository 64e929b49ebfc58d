"""The settings kit that the render specs and the training configs share."""

from dataclasses import dataclass

import pytest

from s3d_data.settings import (Settings, SettingsError, read_toml, setting, table,
                               without_provenance)


class Bad(SettingsError):
    pass


class _S(Settings):
    error = Bad


@dataclass(frozen=True)
class Lens(_S):
    focal: float = setting()
    """Required: no default."""
    stops: tuple = setting((2.0, 4.0), 0.5, 32.0, length=(1, 4))
    """A list of one to four numbers."""


@dataclass(frozen=True)
class Camera(_S):
    name: str = setting("cam", choices=("cam", "other"))
    """One of two names."""
    count: int = setting(1, 1, 10)
    """An int in [1, 10]."""
    lens: Lens = table(Lens)

    def check(self):
        if self.count > 5 and self.name == "cam":
            raise Bad("count > 5 needs name = 'other'")


def test_load_check_and_round_trip(tmp_path):
    cam = Camera.from_dict({"lens": {"focal": 35}})
    assert cam.lens.focal == 35.0 and isinstance(cam.lens.focal, float)
    assert cam.lens.stops == (2.0, 4.0)
    assert Camera.from_dict(cam.to_dict()) == cam
    path = tmp_path / "c.toml"
    path.write_text(cam.to_toml())
    assert Camera.load(path) == cam
    header = cam.to_toml({"note": "x", "versions": {"a": "1", "b": None}})
    assert header.startswith(cam.to_toml()) and '[run.versions]\na = "1"\n' in header
    assert "b =" not in header  # None values are left out
    path.write_text(header)
    with pytest.raises(Bad, match="run: unknown key"):  # a spec refuses it; configs drop it
        Camera.load(path)
    assert Camera.from_dict(without_provenance(read_toml(path, Bad))) == cam
    assert cam.digest() == Camera.from_dict(cam.to_dict()).digest() != \
        cam.replace(count=2).digest()


@pytest.mark.parametrize("data, needle", [
    ({}, r"lens: missing"),
    ({"lens": {}}, r"\[lens\] focal: missing"),
    ({"lens": {"focal": 1, "zoom": 2}}, r"\[lens\] zoom: unknown key; allowed keys: focal, stops"),
    ({"count": 0, "lens": {"focal": 1}}, r"count = 0 is out of range; allowed 1 <= count <= 10"),
    ({"name": "x", "lens": {"focal": 1}}, r"name = 'x': allowed values are 'cam', 'other'"),
    ({"lens": {"focal": 1, "stops": []}}, r"stops = \[\]: expected a list of 1 to 4 numbers"),
    ({"lens": {"focal": "1"}}, r"focal = '1': expected float"),
    ({"count": 6, "lens": {"focal": 1}}, r"count > 5 needs"),
])
def test_bad_data_names_the_key(data, needle):
    with pytest.raises(Bad, match=needle):
        Camera.from_dict(data, origin="here")


def test_replace_checks_and_merges_tables():
    cam = Camera.from_dict({"lens": {"focal": 35}})
    assert cam.replace(lens={"stops": [1.0]}).lens == Lens(35.0, (1.0,))
    with pytest.raises(Bad, match="count = 11 is out of range"):
        cam.replace(count=11)
    with pytest.raises(Bad, match="count > 5 needs"):
        cam.replace(count=6)
    assert cam.replace(count=6, name="other").count == 6


def test_read_toml_names_the_file(tmp_path):
    with pytest.raises(Bad, match="nope.toml: no such lens file"):
        read_toml(tmp_path / "nope.toml", Bad, "lens")
    (tmp_path / "x.toml").write_text("a = = 1")
    with pytest.raises(Bad, match="x.toml: not valid TOML"):
        read_toml(tmp_path / "x.toml", Bad)
