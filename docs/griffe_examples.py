"""A griffe extension for the API reference (mkdocs.yml): the docstrings' reStructuredText bits
rendered as Markdown.

* ``Example:`` sections are doctest sections: griffe's Google-style parser knows the section as
  ``Examples:``; under the singular title it would render the ``>>>`` lines as Markdown (block
  quotes, and ``[...]`` outputs as links).
* ``:math:`x``` becomes ``$x$`` (MathJax, through ``pymdownx.arithmatex``), and the
  cross-reference roles (``:class:`~a.b.C```, ``:func:``, ...) become inline code of the name as
  written (its last part after ``~``).
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_EXAMPLE = re.compile(r"^(\s*)Example:\s*$", re.MULTILINE)
_MATH = re.compile(r":math:`([^`]+)`")
_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|exc|obj|const):`(~?)([^`]+)`")


def _role(m: re.Match[str]) -> str:
    target = m.group(2)
    if "<" in target and target.endswith(">"):  # :func:`title <target>`
        target = target.split("<")[0].strip()
    elif m.group(1):
        target = target.rsplit(".", 1)[-1]
    return f"`{target}`"


def markdown(text: str) -> str:
    """The docstring ``text`` with its reST roles and section titles made Markdown."""
    text = _EXAMPLE.sub(r"\1Examples:", text)
    text = _MATH.sub(lambda m: "$" + m.group(1).strip() + "$", text)
    text = _ROLE.sub(_role, text)
    return text


class ExampleSections(griffe.Extension):
    """Apply :func:`markdown` to every docstring before it is parsed."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown(obj.docstring.value)
