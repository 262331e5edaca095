"""Importing quatjax pulls in none of the optional heavy packages."""

import subprocess
import sys


def test_import_is_light():
    code = (
        "import sys, quatjax, quatjax.splines; "
        "bad = [m for m in ('scipy', 'jaxopt', 'matplotlib') if m in sys.modules]; "
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"quatjax imported {out.stdout.strip()}"
