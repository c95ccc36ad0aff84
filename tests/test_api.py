import importlib
import subprocess
import sys

import pytest

from .conftest import ROOT


@pytest.mark.parametrize(
    "package", ["csm.client", "csm.client.table", "csm.client.tablefile", "csm.server", "csm.tablegen"]
)
def test_public_names_resolve(package):
    mod = importlib.import_module(package)
    assert mod.__all__, f"{package} exports nothing"
    assert len(set(mod.__all__)) == len(mod.__all__)
    for name in mod.__all__:
        assert getattr(mod, name) is not None, f"{package}.{name}"


@pytest.mark.parametrize("package", ["csm.client", "csm.server"])
def test_runtime_packages_do_not_load_pinocchio(package):
    code = (
        f"import sys, {package}, {package}.cli, {package}.__main__\n"
        "bad = sorted(m for m in sys.modules\n"
        "             if m.split('.')[0] == 'pinocchio' or m.startswith('csm.tablegen'))\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_installed_packages_are_under_the_csm_namespace(tmp_path):
    """Outside the repository, only ``csm.*`` imports: no top-level ``client``, ``server`` or ``tablegen``."""
    code = (
        "import importlib.util as u, csm.client, csm.server, csm.tablegen\n"
        "print([m for m in ('client', 'server', 'tablegen') if u.find_spec(m) is not None])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def test_client_source_never_imports_pinocchio():
    for path in (ROOT / "client").rglob("*.py"):
        text = path.read_text()
        assert "import pinocchio" not in text and "from pinocchio" not in text, path
