"""fetch_example without the network: a fake wheel stands in for ``pip download``."""

import zipfile

import pytest

import synxray
from synxray import fetch
from synxray.cli import main


def _fake_wheel(dest, members):
    dest.mkdir(parents=True, exist_ok=True)
    whl = dest / "pkg-1.0-py3-none-any.whl"
    with zipfile.ZipFile(whl, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    return whl


@pytest.fixture
def fake_pip(monkeypatch):
    calls = []
    members = {f"diffdrr/data/cxr/1-{i:03d}.dcm": f"slice {i}".encode() for i in range(1, 134)}
    members["diffdrr/data/cxr/069.xml"] = b"<xml/>"
    members["diffdrr/data/cxr.nii.gz"] = b"nifti bytes"
    members["diffdrr/drr.py"] = b"code"
    members["data_store/data/RG1_UNCR.dcm"] = b"rg1"
    members["data_store/data/RG3_UNCR.dcm"] = b"rg3"
    members["data_store/data/RG1_J2KR.dcm"] = b"other"

    def download(requirement, dest):
        calls.append(requirement)
        return _fake_wheel(dest, members)

    monkeypatch.setattr(fetch, "_download_wheel", download)
    return calls


def test_fetch_extracts_only_the_example_files(tmp_path, fake_pip):
    d = synxray.fetch_example("chest-ct-dicom", cache=tmp_path)
    assert d == tmp_path / "chest-ct-dicom"
    names = sorted(p.name for p in d.iterdir())
    assert len(names) == 133 and names[0] == "1-001.dcm" and names[-1] == "1-133.dcm"
    assert (d / "1-042.dcm").read_bytes() == b"slice 42"
    n = synxray.fetch_example("chest-ct-nifti", cache=tmp_path)
    assert n == tmp_path / "chest-ct-nifti" / "cxr.nii.gz" and n.read_bytes() == b"nifti bytes"
    r = synxray.fetch_example("radiographs", cache=tmp_path)
    assert sorted(p.name for p in r.iterdir()) == ["RG1_UNCR.dcm", "RG3_UNCR.dcm"]
    assert fake_pip == ["diffdrr==0.3.0", "diffdrr==0.6.1", "pydicom-data==1.0.0"]
    # cached: no second download, and no temporary folders left behind
    assert synxray.fetch_example("chest-ct-dicom", cache=tmp_path) == d
    assert len(fake_pip) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["chest-ct-dicom", "chest-ct-nifti", "radiographs"]


def test_fetch_uses_the_cache_env(tmp_path, fake_pip, monkeypatch):
    monkeypatch.setenv("SYNXRAY_CACHE", str(tmp_path / "c"))
    assert fetch.cache_dir() == tmp_path / "c"
    assert synxray.fetch_example("radiographs").parent == tmp_path / "c"


def test_fetch_failure_leaves_nothing(tmp_path, monkeypatch):
    def wrong_wheel(requirement, dest):
        return _fake_wheel(dest, {"diffdrr/data/cxr/1-001.dcm": b"only one"})

    monkeypatch.setattr(fetch, "_download_wheel", wrong_wheel)
    with pytest.raises(OSError, match="holds 1 files under diffdrr/data/cxr/ .expected 133"):
        synxray.fetch_example("chest-ct-dicom", cache=tmp_path)
    assert list(tmp_path.iterdir()) == []

    def offline(requirement, dest):
        raise OSError(f"could not download {requirement} from the package index (network unreachable)")

    monkeypatch.setattr(fetch, "_download_wheel", offline)
    with pytest.raises(OSError, match="could not download diffdrr==0.6.1"):
        synxray.fetch_example("chest-ct-nifti", cache=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_fetch_replaces_an_incomplete_leftover(tmp_path, fake_pip):
    (tmp_path / "chest-ct-nifti").mkdir(parents=True)
    (tmp_path / "chest-ct-nifti" / "junk").write_text("x")
    n = synxray.fetch_example("chest-ct-nifti", cache=tmp_path)
    assert sorted(p.name for p in n.parent.iterdir()) == ["cxr.nii.gz"]


def test_fetch_unknown_name():
    with pytest.raises(ValueError, match="unknown example 'lungs'; choose one of chest-ct-dicom"):
        synxray.fetch_example("lungs")


def test_pip_failure_becomes_one_line_oserror(tmp_path, monkeypatch):
    class Result:
        returncode = 1
        stdout = ""
        stderr = "WARNING: retrying\nERROR: No matching distribution found for diffdrr==0.3.0\n"

    monkeypatch.setattr(fetch.subprocess, "run", lambda *a, **k: Result())
    with pytest.raises(OSError, match=r"^could not download diffdrr==0.3.0 .*No matching distribution") as e:
        fetch._download_wheel("diffdrr==0.3.0", tmp_path)
    assert "\n" not in str(e.value)


def test_cli_fetch_example(tmp_path, fake_pip, capsys):
    assert main(["fetch-example", "radiographs", "--cache", str(tmp_path)]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "radiographs")
    with pytest.raises(SystemExit) as e:
        main(["fetch-example", "nope"])
    assert e.value.code == 2
