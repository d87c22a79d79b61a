"""griffe extension: read jaxfusion's reST-flavoured Google docstrings as Markdown.

The docstrings are Google style (``Args:``, ``Returns:``) written with a few reST habits that
read well in ``help()``; this rewrites them, once the package is loaded, into what
mkdocstrings renders:

* Sphinx roles, ``:func:`~jaxfusion.filters.ekf```, become autorefs links when the target is
  on an API page (a name a documented namespace exports, or one of its members), and inline
  code otherwise (private helpers).  A role whose target exists nowhere is a warning, so a
  strict build fails on a stale reference;
* ``:math:`x``` becomes ``$x$`` and a ``.. math::`` block a ``$$`` block (arithmatex);
* a paragraph ending in ``::`` (the reST literal-block marker) ends in ``:``;
* reST simple tables (``====  ====`` borders) become Markdown tables;
* an ``Args:`` entry naming several parameters (``ys, us: the record``) becomes one entry per
  name with the shared description, so griffe checks each name against the signature.

Which objects are documented is read from the ``::: identifier`` lines of ``docs/**/*.md``.
"""

from __future__ import annotations

import pathlib
import re
from typing import Any

import griffe

DOCS = pathlib.Path(__file__).resolve().parents[1]

_ROLE = re.compile(
    r":(?:py:)?(?P<role>func|class|meth|mod|data|attr|obj|exc|const):`(?P<tilde>~?)(?P<target>[^`]+)`"
)
_MATH_ROLE = re.compile(r":math:`([^`]+)`")
_MATH_DIRECTIVE = re.compile(r"^(?P<indent>\s*)\.\. math::(?P<first>.*)$")
_TABLE_BORDER = re.compile(r"^(?P<indent>\s*)=+(?: +=+)+\s*$")
_SECTION = re.compile(
    r"^(?P<indent>\s*)(?:Args|Arguments|Parameters|Params|Other Parameters|Keyword Args):\s*$"
)
_GROUPED = re.compile(
    r"^(?P<indent>\s*)(?P<names>\*{0,2}\w+(?:\s*,\s*\*{0,2}\w+)+)(?P<type>\s*\([^)]*\))?:(?P<rest>.*)$"
)
_DIRECTIVE_LINE = re.compile(r"^:::\s+(?P<id>\S+)\s*$")


def _documented_identifiers() -> dict[str, bool]:
    """``{identifier: members_shown}`` for every ``::: identifier`` block in the pages."""
    found: dict[str, bool] = {}
    for page in sorted(DOCS.rglob("*.md")):
        lines = page.read_text(encoding="utf-8").splitlines()
        for i, line in enumerate(lines):
            m = _DIRECTIVE_LINE.match(line)
            if not m:
                continue
            options = []
            for nxt in lines[i + 1 :]:
                if nxt.strip() and not nxt.startswith(" "):
                    break
                options.append(nxt.strip())
            found[m["id"]] = "members: false" not in options
    return found


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


class RstDocstrings(griffe.Extension):
    """Rewrite docstrings of the loaded package (see the module docstring)."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        self.collection = pkg.modules_collection
        self.documented = self._documented_paths(pkg)
        for obj in self._walk(pkg):
            if obj.docstring is not None:
                obj.docstring.value = self._rewrite(obj, obj.docstring.value)

    # -- what the API pages show -------------------------------------------------------------

    def _documented_paths(self, pkg: griffe.Module) -> dict[str, str]:
        """Map each shown object's canonical path (and its shown path) to its shown path."""
        shown: dict[str, str] = {}

        def add(path: str, obj: Any, members: bool) -> None:
            try:
                target = obj.final_target if obj.is_alias else obj
            except griffe.AliasResolutionError:
                return
            shown.setdefault(path, path)
            shown.setdefault(target.path, path)
            if not members or target.is_function or target.is_attribute:
                return
            for name, member in target.members.items():
                if name.startswith("_") or not member.is_public:
                    continue
                if member.is_alias:
                    try:
                        if member.final_target.is_module:
                            continue
                    except griffe.AliasResolutionError:
                        continue
                elif member.is_module:
                    continue
                add(f"{path}.{name}", member, members=True)

        for identifier, members in _documented_identifiers().items():
            if not identifier.startswith(pkg.name):
                continue
            try:
                obj = self.collection.get_member(identifier)
            except KeyError:
                continue  # mkdocstrings reports an unknown identifier itself
            add(identifier, obj, members)
        return shown

    def _walk(self, obj: Any):
        yield obj
        for member in obj.members.values():
            if not member.is_alias:
                yield from self._walk(member)

    # -- the rewrites ------------------------------------------------------------------------

    def _rewrite(self, obj: Any, text: str) -> str:
        text = _ROLE.sub(lambda m: self._reference(obj, m), text)
        text = _MATH_ROLE.sub(lambda m: f"${m[1].strip()}$", text)
        lines = text.splitlines()
        lines = _math_blocks(lines)
        lines = _tables(lines)
        lines = _grouped_parameters(lines)
        lines = [re.sub(r"(\S)::\s*$", r"\1:", ln) for ln in lines if ln.strip() != "::"]
        return "\n".join(lines)

    def _reference(self, obj: Any, m: re.Match) -> str:
        target = re.sub(r"\s+", "", m["target"]).removesuffix("()")
        display = target.lstrip(".").rsplit(".", 1)[-1] if m["tilde"] else target.lstrip(".")
        path = self._resolve(obj, target)
        if path is None and self._external(obj, target):
            return f"`{display}`"  # jax, numpy, matplotlib, ...: no inventories offline
        if path is None:
            griffe.logger.warning(
                "%s:%s: reference %r in the docstring of %s resolves to nothing",
                obj.relative_filepath if obj.relative_filepath else obj.path,
                obj.docstring.lineno if obj.docstring else "?",
                m[0],
                obj.path,
            )
            return f"`{display}`"
        if m["role"] in ("meth", "func") and not display.endswith(")"):
            display += "()"
        link = self._shown(path)
        return f"[`{display}`][{link}]" if link else f"`{display}`"

    def _resolve(self, obj: Any, target: str) -> str | None:
        candidates = []
        if target.startswith("."):
            module = obj.module
            base = module.path if module.is_package else module.parent.path
            candidates.append(base + target)
            target = target.lstrip(".")
        else:
            candidates.append(target)
        head, _, tail = target.partition(".")
        try:
            resolved = obj.resolve(head)
            candidates.append(resolved + ("." + tail if tail else ""))
        except griffe.NameResolutionError:
            pass
        for path in candidates:
            found = self._lookup(path)
            if found is not None:
                return found
        return None

    def _external(self, obj: Any, target: str) -> bool:
        """Whether ``target`` names something outside the package (``jax.jvp``, ``np.ndarray``)."""
        head = target.lstrip(".").partition(".")[0]
        if head == obj.package.name:
            return False
        try:
            return obj.resolve(head).partition(".")[0] != obj.package.name
        except griffe.NameResolutionError:
            return "." in target.lstrip(".")  # a dotted name from a module never imported here

    def _lookup(self, path: str) -> str | None:
        """The canonical path of the object at ``path`` (following aliases), or None."""
        parts = path.split(".")
        try:
            obj = self.collection.get_member(parts[0])
            for part in parts[1:]:
                if obj.is_alias:
                    obj = obj.final_target
                obj = obj.members[part]
            if obj.is_alias:
                obj = obj.final_target
        except (KeyError, griffe.AliasResolutionError, griffe.CyclicAliasError):
            return None
        return obj.path

    def _shown(self, path: str) -> str | None:
        if path in self.documented:
            return self.documented[path]
        return None


def _math_blocks(lines: list[str]) -> list[str]:
    out: list[str] = []
    i = 0
    while i < len(lines):
        m = _MATH_DIRECTIVE.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent = m["indent"]
        i += 1
        body = [m["first"]]
        while i < len(lines) and (not lines[i].strip() or _indent(lines[i]) > len(indent)):
            body.append(lines[i])
            i += 1
        while body and not body[-1].strip():
            lines.insert(i, body.pop())  # trailing blank lines stay outside the block
        content = [ln.strip() for ln in body if ln.strip()]
        out += ["", f"{indent}$$", *[indent + ln for ln in content], f"{indent}$$", ""]
    return out


def _tables(lines: list[str]) -> list[str]:
    """reST simple tables: a border, optional header rows and a border, rows, a border.

    The closing border is the first one followed by a blank line (or the end); a row line
    indented past the table's first column continues the previous row's last cell.
    """
    out: list[str] = []
    i = 0
    while i < len(lines):
        m = _TABLE_BORDER.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent, ncols = m["indent"], len(lines[i].split())
        parts: list[list[list[str]]] = [[]]
        j = i + 1
        while j < len(lines):
            line = lines[j]
            j += 1
            if _TABLE_BORDER.match(line):
                if j >= len(lines) or not lines[j].strip():
                    break
                parts.append([])
            elif not line.strip():
                continue
            elif _indent(line) > len(indent) and parts[-1]:
                parts[-1][-1][-1] += " " + line.strip()
            else:
                cells = re.split(r"\s{2,}", line.strip(), maxsplit=ncols - 1)
                parts[-1].append(cells + [""] * (ncols - len(cells)))
        head = parts[0][0] if len(parts) > 1 and parts[0] else [""] * ncols
        rows = [row for part in parts[1 if len(parts) > 1 else 0 :] for row in part]
        cell = lambda s: s.replace("|", "\\|")  # noqa: E731
        out += ["", indent + "| " + " | ".join(cell(c) for c in head) + " |"]
        out.append(indent + "|" + "---|" * ncols)
        out += [indent + "| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
        out.append("")
        i = j
    return out


def _grouped_parameters(lines: list[str]) -> list[str]:
    out: list[str] = []
    section_indent = None
    entry_indent = None
    i = 0
    while i < len(lines):
        line = lines[i]
        sec = _SECTION.match(line)
        if sec:
            section_indent, entry_indent = _indent(line), None
            out.append(line)
            i += 1
            continue
        if section_indent is not None and line.strip():
            if _indent(line) <= section_indent:
                section_indent = None
            elif entry_indent is None:
                entry_indent = _indent(line)
        m = _GROUPED.match(line) if section_indent is not None else None
        if m and _indent(line) == entry_indent:
            continuation = []
            i += 1
            while i < len(lines) and (not lines[i].strip() or _indent(lines[i]) > entry_indent):
                continuation.append(lines[i])
                i += 1
            for name in re.split(r"\s*,\s*", m["names"]):
                out.append(f"{m['indent']}{name}{m['type'] or ''}:{m['rest']}")
                out += continuation
            continue
        out.append(line)
        i += 1
    return out
