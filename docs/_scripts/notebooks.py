"""mkdocs hook: the notebooks in ``notebooks/`` become pages under ``notebooks/``.

They stay where the test suite runs them (one copy of each); this adds them to the build's
files before mkdocs-jupyter converts them.  The notebook pages' own MathJax 2 loader is
dropped: the site loads MathJax 3 once for every page (``docs/_static/mathjax.js``), and two
versions on one page would fight over ``window.MathJax``.
"""

from __future__ import annotations

import pathlib
import re

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = pathlib.Path(__file__).resolve().parents[2]
NOTEBOOKS = ROOT / "notebooks"

_NBCONVERT_MATHJAX = re.compile(
    r"<!-- Load mathjax -->.*?<!-- End of mathjax configuration -->", re.DOTALL
)


@event_priority(100)  # before mkdocs-jupyter's on_files picks the notebooks up
def on_files(files, config):
    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        files.append(
            File(
                f"notebooks/{path.name}",
                src_dir=str(ROOT),
                dest_dir=config.site_dir,
                use_directory_urls=config.use_directory_urls,
            )
        )
    return files


def on_page_content(html, page, config, files):
    if page.file.src_uri.endswith(".ipynb"):
        html = _NBCONVERT_MATHJAX.sub("", html)
    return html
