"""The generated scenario reference is current, and covers every key."""

from pathlib import Path

from testbed.spec import reference as docs

ROOT = Path(__file__).resolve().parent.parent


def test_scenario_reference_is_current(capsys):
    assert docs.main(["--root", str(ROOT), "--check"]) == 0, capsys.readouterr().err


def test_a_stale_reference_is_noticed(tmp_path, monkeypatch, capsys):
    ref = tmp_path / docs.REFERENCE
    ref.parent.mkdir(parents=True)
    assert docs.main(["--root", str(tmp_path), "--check"]) == 1  # missing
    ref.write_text(docs.scenario_reference())
    assert docs.main(["--root", str(tmp_path), "--check"]) == 0
    # the schema's text changes (a meaning edited): the file on disk is now stale
    monkeypatch.setitem(docs.MEANINGS, "dt", ("s", "something else"))
    assert docs.main(["--root", str(tmp_path), "--check"]) == 1
    assert "stale" in capsys.readouterr().err


def test_every_key_has_a_meaning_and_every_meaning_a_key():
    keys = docs.scenario_keys()
    assert [k.key for k in keys if not k.meaning] == []
    names = {k.key for k in keys}
    assert sorted(set(docs.MEANINGS) - names) == []
    for dotted in ("dt", "uavs[].position", "protocol.v0.period", "topology.switch[].at"):
        assert dotted in names
