"""mkdocs hook: files kept outside ``docs/`` become pages at the same path.

The notebooks (``notebooks/*.ipynb``) stay where the test suite runs them, and the benchmark
tables (``benchmarks/results/*.md``) where the benchmarks write them: one copy of each.  This
adds them to the build's files before mkdocs-jupyter converts the notebooks.

The notebook pages' own MathJax 2 loader is dropped: the site loads MathJax 3 once for every
page (``docs/_static/mathjax.js``), and two versions on one page would fight over
``window.MathJax``.
"""

from __future__ import annotations

import pathlib
import re

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUTSIDE = ("notebooks/*.ipynb", "benchmarks/results/*.md")

_NBCONVERT_MATHJAX = re.compile(
    r"<!-- Load mathjax -->.*?<!-- End of mathjax configuration -->", re.DOTALL
)


@event_priority(100)  # before mkdocs-jupyter's on_files picks the notebooks up
def on_files(files, config):
    for pattern in OUTSIDE:
        for path in sorted(ROOT.glob(pattern)):
            files.append(
                File(
                    path.relative_to(ROOT).as_posix(),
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
