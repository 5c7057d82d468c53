import subprocess
import sys


def test_import_abot_edge_pulls_no_heavy_deps():
    code = (
        "import sys, abot_edge, abot_edge.cli, abot_devices;"
        "bad = [m for m in ('torch', 'depthai', 'serial', 'abot_export') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"import abot_edge pulled in: {out.stdout.strip()}"


def test_cli_help_lists_commands():
    out = subprocess.run([sys.executable, "-m", "abot_edge.cli", "--help"], capture_output=True, text=True, check=True)
    for cmd in ("run", "export", "verify", "model-info", "demo"):
        assert cmd in out.stdout
