import json
import subprocess
import sys

from conftest import make_model

import iavca
from iavca.cli import main


def test_version_and_help_through_the_console_script():
    out = subprocess.run([sys.executable, "-m", "iavca.cli", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"iavca {iavca.__version__}"
    out = subprocess.run([sys.executable, "-m", "iavca.cli", "--help"], capture_output=True, text=True, check=True)
    for command in ("plugins", "quality", "convert"):
        assert command in out.stdout


def test_quality_table_and_json(tmp_path, capsys):
    path = tmp_path / "m.k"
    iavca.write_model(make_model(3), path)
    assert main(["quality", str(path)]) == 0
    table = capsys.readouterr().out
    assert "inverted" in table and "skin" in table
    assert main(["quality", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["n_elements"] == 162 and data["n_inverted"] == 0


def test_quality_strict_exit_status(tmp_path, capsys):
    model = make_model(2)
    xyz = model.nodes_mm.copy()
    xyz[model.tets[0, 0]] = 2 * xyz[model.tets[0, 1:]].mean(axis=0) - xyz[model.tets[0, 0]]
    iavca.write_model(model.with_nodes(xyz), tmp_path / "bad.npz")
    assert main(["quality", str(tmp_path / "bad.npz"), "--strict"]) == 3


def test_convert_and_errors(tmp_path, capsys):
    src = tmp_path / "m.npz"
    iavca.write_model(make_model(2), src)
    assert main(["convert", str(src), str(tmp_path / "out" / "m.k"), "--split"]) == 0
    assert (tmp_path / "out" / "Nodes.k").exists()
    capsys.readouterr()
    assert main(["convert", str(src), str(src)]) == 1
    assert "is the file this model was read from" in capsys.readouterr().err
    assert main(["quality", str(tmp_path / "missing.k")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("iavca: error: ") and "no such file" in err and err.count("\n") == 1


def test_strict_counts_needles_and_skin_overlap_as_misses():
    """``iavca repose --strict`` fails a frame with inverted elements, with an element below
    the gate's needle bounds (altitude 0.3 mm, dihedral 2 deg), or with skin inside the body
    or skin triangles crossing."""
    from types import SimpleNamespace

    from iavca.cli.repose import _missed
    from iavca.repositioning.settings import GateSettings

    s = GateSettings()

    def quality(**kw):
        base = dict(n_inverted=0, min_altitude_mm=0.31, min_dihedral_deg=2.5, skin_nodes_inside_body=0)
        return SimpleNamespace(**{**base, "skin_faces_crossing": 0, **kw})

    assert _missed(quality(), s) == ""
    assert _missed(quality(n_inverted=2, min_altitude_mm=0.4, min_dihedral_deg=3.0), s) == "2 inverted"
    thin = quality(min_altitude_mm=0.12, min_dihedral_deg=1.5)
    assert _missed(thin, s) == "altitude 0.120 < 0.3 mm, dihedral 1.50 < 2 deg"
    folded = quality(skin_nodes_inside_body=4, skin_faces_crossing=7)
    assert _missed(folded, s) == "4 skin nodes inside the body, 7 skin triangle pairs crossing"
