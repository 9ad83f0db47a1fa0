import subprocess
import sys


def test_import_silkjax_is_light():
    code = (
        "import sys, silkjax, silkjax.spectral, silkjax.fit, silkjax.synthetic, silkjax.io;"
        "bad = [m for m in ('serial', 'moderngl', 'silkjax_cli', 'silkjax_rig', 'matplotlib', 'OpenImageIO') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"import silkjax pulled in {out.stdout.strip()}"


def test_cli_help_does_not_import_jax():
    code = "import sys; from silkjax_cli.main import build_parser; build_parser().format_help(); print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
