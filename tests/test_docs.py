"""The documentation site builds strictly, and the README stays a short front page.

The strict build fails on any warning: a `::: name` or a docstring reference to something that
no longer exists, a docstring griffe cannot parse (an argument the signature lacks, say), a
broken link between pages.  The notebooks are converted, not executed (`make docs` runs them).
"""

import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_docs_build_strict(tmp_path):
    env = dict(os.environ, JAXFUSION_DOCS_EXECUTE="false", NO_MKDOCS_2_WARNING="1")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    site = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(site)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # The pages exist, and the API reference documents the public names (not private paths).
    filters = (site / "api" / "filters" / "index.html").read_text(encoding="utf-8")
    assert 'id="jaxfusion.filters.ekf"' in filters
    assert 'id="jaxfusion.filters.particle_filter"' in filters
    ssm = (site / "api" / "ssm" / "index.html").read_text(encoding="utf-8")
    assert 'id="jaxfusion.ssm.NonlinearGaussianSSM"' in ssm
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        assert (site / "notebooks" / nb.stem / "index.html").is_file(), nb.name
    for page in ("own-model", "performance", "cli", "formats"):
        assert (site / page / "index.html").is_file(), page


def test_readme_is_short_and_has_the_quick_start():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) < 130
    assert "make demo" in text
    assert "make test" in text
