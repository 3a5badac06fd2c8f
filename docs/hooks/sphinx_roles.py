"""MkDocs hook: Sphinx roles in the docstrings (``:class:`~fim_env.grid.GridSpec```) as cross-references.

The docstrings are Google style with a few Sphinx roles. Rendered as Markdown, a role reads
``:class:<code>~fim_env.grid.GridSpec</code>``; this hook turns it into an optional autorefs reference: a link where
the object is on an API page, the plain name where it is not (``~`` keeps only the last part of the name, as in
Sphinx). An optional reference never fails the build, so private helpers may be named too.
"""

from __future__ import annotations

import html
import re
from typing import Any

ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|exc|obj|const|py:\w+):<code>(~?)([^<]+)</code>")


def _replace(match: re.Match[str]) -> str:
    short, name = match.group(1), html.unescape(match.group(2)).strip()
    identifier = name.lstrip(".").removesuffix("()")
    title = identifier.rsplit(".", 1)[-1] if short else identifier
    return f'<autoref identifier="{html.escape(identifier)}" optional><code>{html.escape(title)}</code></autoref>'


def convert(text: str) -> str:
    """``text`` (HTML) with every role turned into an optional autorefs reference."""
    return ROLE.sub(_replace, text)


def on_page_content(html_text: str, page: Any, config: Any, files: Any) -> str:  # noqa: ARG001
    """MkDocs hook: convert the roles of a rendered page."""
    return convert(html_text)
