"""The safe model format (never executes pickled code) and spec/model shape checks."""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path

import pytest
import torch
from torch import nn

from sarpdsl.errors import ModelFormatError, OutputError, ShapeError
from sarpdsl.language.spec import parse_spec
from sarpdsl.networks.compose import check_models, joint_forward
from sarpdsl.networks.models import architecture, load_model, mlp, model_hash, save_model


class _MakesMarker:
    """Unpickling this object creates ``path``: the payload of a malicious model file."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[object, tuple[object, ...]]:
        return (Path.touch, (self.path,))


@pytest.mark.parametrize(
    "model",
    [
        mlp(5, [8, 8], 3),
        mlp(5, [8], 3, activation="tanh", out_activation="sigmoid"),
        mlp(5, [4], 2, activation="sigmoid", out_activation="softmax"),
        nn.Sequential(nn.Linear(5, 3, bias=False)),
    ],
    ids=["relu", "tanh-sigmoid", "softmax", "no-bias"],
)
def test_round_trip_is_exact(tmp_path: Path, model: nn.Sequential) -> None:
    save_model(model, tmp_path / "m.sarpmodel")
    back = load_model(tmp_path / "m.sarpmodel")
    assert architecture(back) == architecture(model)
    assert model_hash(back) == model_hash(model)
    x = torch.randn(16, 5)
    assert torch.equal(back(x), model.eval()(x))
    assert not back.training


def test_malicious_pickle_is_rejected_and_not_executed(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    # a real torch.save zip file, with the tag of our format, smuggling an object with __reduce__
    buf = io.BytesIO()
    torch.save({"format": "sarpdsl-model", "version": 1, "arch": "[]", "state_dict": {}, "x": _MakesMarker(marker)}, buf)
    evil = tmp_path / "evil.sarpmodel"
    evil.write_bytes(buf.getvalue())
    # the control: an unsafe loader really would run the payload (so the test below can fail)
    torch.load(io.BytesIO(buf.getvalue()), weights_only=False)
    assert marker.exists()
    marker.unlink()

    with pytest.raises(ModelFormatError, match="refusing to execute pickled code"):
        load_model(evil)
    assert not marker.exists()
    # a plain pickle stream (the pre-zip torch format) is refused the same way
    raw = tmp_path / "raw.sarpmodel"
    raw.write_bytes(pickle.dumps({"format": "sarpdsl-model", "x": _MakesMarker(marker)}, protocol=2))
    with pytest.raises(ModelFormatError, match="pickled code"):
        load_model(raw)
    assert not marker.exists()


def test_whole_module_pickle_is_rejected(tmp_path: Path) -> None:
    # `torch.save(model)` pickles the nn.Module class itself: loading it needs pickled code
    path = tmp_path / "module.pt"
    torch.save(mlp(3, [4], 2), path)
    with pytest.raises(ModelFormatError, match="pickled code"):
        load_model(path)


def test_wrong_or_corrupt_files(tmp_path: Path) -> None:
    with pytest.raises(ModelFormatError, match="no such model file"):
        load_model(tmp_path / "missing.sarpmodel")
    (tmp_path / "junk.sarpmodel").write_bytes(b"\x00 not a torch file \xff" * 8)
    with pytest.raises(ModelFormatError, match="not a safe sarpdsl model file"):
        load_model(tmp_path / "junk.sarpmodel")
    torch.save({"state_dict": mlp(3, [4], 2).state_dict()}, tmp_path / "untagged.sarpmodel")
    with pytest.raises(ModelFormatError, match="missing format tag"):
        load_model(tmp_path / "untagged.sarpmodel")
    # weights that do not fit the declared architecture
    torch.save({"format": "sarpdsl-model", "version": 1, "arch": '[{"type": "linear", "in": 3, "out": 2}]',
                "state_dict": mlp(3, [4], 2).state_dict()}, tmp_path / "mismatch.sarpmodel")
    with pytest.raises(ModelFormatError, match="corrupt model file"):
        load_model(tmp_path / "mismatch.sarpmodel")
    torch.save({"format": "sarpdsl-model", "version": 1, "arch": '[{"type": "conv"}]', "state_dict": {}},
               tmp_path / "conv.sarpmodel")
    with pytest.raises(ModelFormatError, match="layer 0: unsupported layer type 'conv'"):
        load_model(tmp_path / "conv.sarpmodel")


def test_unsupported_layers_cannot_be_saved(tmp_path: Path) -> None:
    with pytest.raises(ModelFormatError, match="layer 1: unsupported layer type LeakyReLU"):
        save_model(nn.Sequential(nn.Linear(3, 4), nn.LeakyReLU(), nn.Linear(4, 1)), tmp_path / "m.sarpmodel")
    with pytest.raises(ModelFormatError, match="Softmax must act on the last dim"):
        architecture(nn.Sequential(nn.Linear(3, 4), nn.Softmax(dim=0)))
    with pytest.raises(ModelFormatError, match=r"nn\.Sequential"):
        architecture(nn.Linear(3, 4))
    assert not list(tmp_path.iterdir())  # nothing written


def test_failed_save_keeps_the_old_file_and_leaves_no_temp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "m.sarpmodel"
    old = mlp(3, [4], 2)
    save_model(old, path)
    before = path.read_bytes()

    def fail(src: str, dst: str) -> None:
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OutputError, match=r"m\.sarpmodel: cannot be written: disk full \(simulated\)"):
        save_model(mlp(3, [4], 2), path)  # one line naming the file, not the OSError
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.sarpmodel"]


_SPEC = """state   x[t=3, ch=2]
action  a[2]
feature z[4]
predictor input = [x, a]

constraint c: z <= 1
"""


def test_shape_mismatch_names_both_shapes_and_the_declaration() -> None:
    spec = parse_spec(_SPEC, "shapes.sarp")
    good_pol, good_pred = mlp(6, [8], 2), mlp(8, [8], 4)
    check_models(spec.layout, good_pol, good_pred)
    x = joint_forward(spec.layout, good_pol, good_pred, torch.zeros(5, 6))
    assert x.shape == (5, 6 + 2 + 4)
    cases = [
        (mlp(7, [8], 2), good_pred, r"policy takes input of shape \(N, 7\), but state `x`\[t=3, ch=2\] "
                                    r"declared at shapes\.sarp:1:\d+ has shape \(N, 6\)"),
        (mlp(6, [8], 3), good_pred, r"policy returns shape \(N, 3\), but action `a`\[.*\] "
                                    r"declared at shapes\.sarp:2:\d+ has shape \(N, 2\)"),
        (good_pol, mlp(9, [8], 4), r"predictor takes input of shape \(N, 9\), but the predictor input "
                                   r"declared at shapes\.sarp:4:\d+ has shape \(N, 8\)"),
        (good_pol, mlp(8, [8], 5), r"predictor returns shape \(N, 5\), but feature `z`\[.*\] "
                                   r"declared at shapes\.sarp:3:\d+ has shape \(N, 4\)"),
    ]
    for pol, pred, msg in cases:
        with pytest.raises(ShapeError, match=msg):
            check_models(spec.layout, pol, pred)
    with pytest.raises(ShapeError, match=r"declares a predictive model at shapes\.sarp:4:\d+, but none was given"):
        check_models(spec.layout, good_pol, None)
    no_pred = parse_spec("state x[6]\naction a[2]\nconstraint c: a <= 1\n", "np.sarp")
    with pytest.raises(ShapeError, match="declares no feature tensor"):
        check_models(no_pred.layout, good_pol, good_pred)


def test_repair_reports_shape_mismatch_before_doing_work() -> None:
    from sarpdsl.repairing.sarp import repair
    spec = parse_spec(_SPEC, "shapes.sarp")
    with pytest.raises(ShapeError, match=r"\(N, 7\).*shapes\.sarp:1:\d+.*\(N, 6\)"):
        repair(spec, mlp(7, [8], 2), mlp(8, [8], 4), torch.zeros(4, 7), progress=False)


def test_atomic_write_gives_a_normal_file_mode(tmp_path: Path) -> None:
    """Reports and models written atomically are readable like files written with open() (not 0600)."""
    import os
    import stat

    from sarpdsl.networks.models import _UMASK, atomic_write_bytes

    p = tmp_path / "report.json"
    atomic_write_bytes(p, b"{}")
    assert p.read_bytes() == b"{}"
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o666 & ~_UMASK
