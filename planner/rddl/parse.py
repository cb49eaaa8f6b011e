"""Stage 1, ``parse``: RDDL domain and instance text -> the lifted AST (pyRDDLGym 2.7's parser objects).

The domain text and the instance text are parsed separately, so every syntax error is reported with the line of
its own file. pyRDDLGym's lexer silently skips illegal characters and its error handler crashes at the end of the
input; both are replaced here so that every problem becomes an ``RDDLError`` with file, line and the offending text.
A binary file (NUL bytes) is refused by name, and no fragment shown in an error carries control characters.
After parsing, the blocks are checked against each other (the instance names the domain and its non-fluents block).

Parentheses: ply's LALR parser needs no recursion, however deep the nesting, but pyRDDLGym wraps the expression in
one more ``Expression`` per pair of parentheses, and its ``etype``/``args`` then recurse through the whole chain (3,000
pairs around one term exceed Python's recursion limit wherever they are read). ``parse`` collapses every such chain
to the expression it wraps, without recursion, so later stages see each expression once, whatever its parentheses.
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass
from functools import cache, cached_property
from typing import Any

from ply import yacc
from pyRDDLGym.core.debug.exception import RDDLParseError
from pyRDDLGym.core.parser.cpf import CPF
from pyRDDLGym.core.parser.domain import Domain
from pyRDDLGym.core.parser.expr import Expression
from pyRDDLGym.core.parser.instance import Instance
from pyRDDLGym.core.parser.nonfluents import NonFluents
from pyRDDLGym.core.parser.parser import RDDLlex, RDDLParser

from planner.rddl.errors import RDDLError


@dataclass(frozen=True)
class Source:
    """One RDDL text and the name it is reported under (a file path or ``<text>``)."""

    name: str
    text: str

    def line_of(self, offset: int) -> tuple[int, str]:
        """The 1-based line number and the text of the line holding character ``offset`` (``printable``)."""
        offset = max(0, min(offset, len(self.text)))
        start = self.text.rfind("\n", 0, offset) + 1
        end = self.text.find("\n", offset)
        return self.text.count("\n", 0, offset) + 1, printable(self.text[start:end if end >= 0 else len(self.text)])

    @cached_property
    def code(self) -> str:
        """The text with every ``//`` comment blanked (same length, so offsets and lines are the text's)."""
        return re.sub(r"//[^\n]*", lambda m: " " * len(m.group(0)), self.text)

    def error(self, message: str, needle: str | None = None, declared: bool = False) -> RDDLError:
        """An ``RDDLError`` in this source, located at the first whole-word occurrence of ``needle`` outside comments
        (``declared``: at its declaration ``needle(...) : { <kind>-fluent`` if there is one)."""
        if needle:
            word = rf"(?<![\w\-]){re.escape(needle)}(?![\w\-])"
            declaration = word + r"\s*(\([^)]*\))?\s*:\s*\{\s*[a-z]+-fluent"
            match = (re.search(declaration, self.code) if declared else None) or re.search(word, self.code)
            if match:
                line, fragment = self.line_of(match.start())
                return RDDLError(message, self.name, line, fragment)
        return RDDLError(message, self.name)


def printable(text: str, limit: int = 200) -> str:
    """``text`` safe to show on a terminal: control characters (NUL, escapes; tabs excepted) as ``\\xNN``, cut at
    ``limit`` characters."""
    shown = "".join(c if c.isprintable() or c == "\t" else repr(c)[1:-1] for c in text[:limit])
    return shown + (" ..." if len(text) > limit else "")


def _check_text(source: Source) -> None:
    """``RDDLError`` for a binary file (one with NUL bytes): named, located, never echoed."""
    offset = source.text.find("\0")
    if offset >= 0:
        line, _ = source.line_of(offset)
        raise RDDLError("binary data (a NUL byte), not RDDL text: is this the right file?", source.name, line)


@dataclass(frozen=True)
class ParsedRDDL:
    """The lifted AST of one domain + instance pair (read-only by convention: later stages never mutate it).

    ``non_fluents`` is ``None`` when the instance neither names nor contains a non-fluents block.
    """

    domain: Domain
    non_fluents: NonFluents | None
    instance: Instance
    domain_source: Source
    instance_source: Source


class _LexError(Exception):
    def __init__(self, offset: int, char: str) -> None:
        super().__init__(char)
        self.offset = offset
        self.char = char


class _SyntaxError(Exception):
    def __init__(self, offset: int | None, value: Any) -> None:
        super().__init__(value)
        self.offset = offset
        self.value = value


class _StrictLexer(RDDLlex):
    """pyRDDLGym's lexer, except that an illegal character is an error instead of a warning."""

    def t_error(self, t: Any) -> None:
        raise _LexError(t.lexpos, t.value[0])


class _StrictParser(RDDLParser):
    """pyRDDLGym's grammar; returns the block dictionary and reports syntax errors by character offset."""

    def __init__(self) -> None:
        super().__init__(lexer=None, verbose=False)
        self.lexer = _StrictLexer()
        self.lexer.build()
        self.tokens = self.lexer.tokens

    def p_rddl(self, p: Any) -> None:
        '''rddl : rddl_block'''
        p[0] = p[1]

    def p_error(self, p: Any) -> None:
        if p is None:
            raise _SyntaxError(None, None)
        raise _SyntaxError(p.lexpos, p.value)

    def build(self, **kwargs: Any) -> None:
        # The grammar is pyRDDLGym's own, so its shipped LALR tables match (ply checks the grammar signature and
        # regenerates them in memory if they do not); nothing is written to disk.
        self._parser = yacc.yacc(module=self, tabmodule="pyRDDLGym.core.parser.parsetab", write_tables=False,
                                 debug=False, errorlog=yacc.NullLogger(), **kwargs)


_LOCK = threading.Lock()


@cache
def _parser() -> _StrictParser:
    parser = _StrictParser()
    parser.build()
    return parser


def warm_up() -> None:
    """Build the parser now (a long-running process can pay this once at start instead of on its first parse)."""
    with _LOCK:
        _parser()


def _parse_blocks(source: Source) -> dict[str, Any]:
    """Parse one text into its blocks ``{'domain': ..., 'non_fluents': ..., 'instance': ...}`` (those present)."""
    with _LOCK:
        parser = _parser()
        parser.lexer.build()  # fresh lexer state (line counter, position) for every text
        try:
            blocks = parser.parse(source.text)
        except _LexError as exc:
            line, fragment = source.line_of(exc.offset)
            raise RDDLError(f"illegal character {exc.char!r}", source.name, line, fragment) from None
        except _SyntaxError as exc:
            if exc.offset is None:
                line = source.text.rstrip().count("\n") + 1
                raise RDDLError("syntax error: unexpected end of input (unbalanced brackets or a missing ';'?)",
                                source.name, line, source.text.rstrip().rsplit("\n", 1)[-1]) from None
            line, fragment = source.line_of(exc.offset)
            raise RDDLError(f"syntax error at {exc.value!r}", source.name, line, fragment) from None
        except KeyError as exc:
            raise source.error(f"the domain has no {exc.args[0]} section", "domain") from None
        except RDDLParseError as exc:
            raise RDDLError(f"cannot parse: {exc}", source.name) from None
    return blocks or {}


def _normalize_newlines(text: str) -> str:
    """Windows (CRLF) and old Mac (CR) line ends as LF: the lexer counts lines on LF only."""
    return text.replace("\r\n", "\n").replace("\r", "\n")


def parse(domain_text: str, instance_text: str, domain_name: str = "<domain>",
          instance_name: str = "<instance>") -> ParsedRDDL:
    """Parse a domain text and an instance text (which holds the non-fluents and instance blocks).

    Either text may hold several blocks (a whole problem in one text is accepted), but each block kind must
    appear exactly once overall. Raises ``RDDLError`` naming file and line.
    """
    domain_source = Source(domain_name, _normalize_newlines(domain_text))
    instance_source = Source(instance_name, _normalize_newlines(instance_text))
    found: dict[str, tuple[Any, Source]] = {}
    for source in (domain_source, instance_source):
        _check_text(source)
        for kind, block in _parse_blocks(source).items():
            if kind == "policy":
                raise source.error("policy blocks are not part of a planning problem", "policy")
            if kind in found:
                raise source.error(f"a second {kind.replace('_', '-')} block (the first is in {found[kind][1].name})",
                                   block.name)
            found[kind] = (block, source)
    if "domain" not in found:
        raise RDDLError("no domain block found", domain_source.name)
    if "instance" not in found:
        raise RDDLError("no instance block found", instance_source.name)
    domain, _ = found["domain"]
    _collapse_parentheses(domain)
    instance, inst_source = found["instance"]
    non_fluents = _matching_non_fluents(domain, instance, inst_source, found.get("non_fluents"))
    return ParsedRDDL(domain, non_fluents, instance, domain_source, instance_source)


def _collapse_parentheses(domain: Domain) -> None:
    """Make every ``Expression`` of ``domain`` whose content is another ``Expression`` (one per pair of parentheses)
    hold the innermost content itself; iterative. Only objects this parse created are changed."""
    stack: list[Any] = [domain.cpfs, domain.reward, domain.preconds, domain.terminals, domain.invariants,
                        domain.constraints]
    while stack:
        item = stack.pop()
        if isinstance(item, Expression):
            inner = item._expr
            while isinstance(inner, Expression):
                inner = inner._expr
            item._expr = inner
            stack.append(inner)
        elif isinstance(item, (list, tuple)):
            stack.extend(item)
        elif isinstance(item, CPF):
            stack.append(item.expr)


def _matching_non_fluents(domain: Domain, instance: Instance, inst_source: Source,
                          nf_found: tuple[NonFluents, Source] | None) -> NonFluents | None:
    """Check that instance and non-fluents blocks belong to ``domain``; return the non-fluents block."""
    inst_domain = getattr(instance, "domain", None)
    if inst_domain != domain.name:
        raise inst_source.error(f"instance {instance.name} is for domain {inst_domain!r}, but the domain is "
                                f"{domain.name!r}", inst_domain or instance.name)
    wanted = getattr(instance, "non_fluents", None)
    if nf_found is None:
        if wanted is not None:
            raise inst_source.error(f"instance {instance.name} names non-fluents {wanted!r}, which is missing",
                                    wanted)
        return None
    nf, nf_source = nf_found
    if wanted is not None and wanted != nf.name:
        raise inst_source.error(f"instance {instance.name} names non-fluents {wanted!r}, but the block given is "
                                f"{nf.name!r}", wanted)
    nf_domain = getattr(nf, "domain", None)
    if nf_domain != domain.name:
        raise nf_source.error(f"non-fluents {nf.name} are for domain {nf_domain!r}, but the domain is "
                              f"{domain.name!r}", nf_domain or nf.name)
    return nf
