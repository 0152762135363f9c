"""The package's layout as the README describes it: the design card's files where it puts them,
few modules at the top, small modules and functions, no import circle (type-only imports
included), and comments that say what the code is, not its history."""

import ast
import io
import pathlib
import re
import tokenize

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "arbjax"
MODULES = sorted(PACKAGE.rglob("*.py"))


def _name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_the_design_cards_files_and_few_top_level_modules():
    for fixed in ("env.py", "ddpg.py", "vonmises.py", "rrt_dataset/__init__.py"):
        assert (PACKAGE / fixed).is_file(), fixed
    top = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert len(top) <= 12, top


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_module_over_400_lines_and_no_function_over_120(path):
    text = path.read_text(encoding="utf-8")
    assert text.count("\n") <= 400, f"{path.name}: {text.count(chr(10))} lines"
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            assert node.end_lineno - node.lineno + 1 <= 120, f"{path.name}:{node.lineno} {node.name}"


def _imports() -> dict[str, set[str]]:
    """{module: the arbjax modules it imports}, `if TYPE_CHECKING:` imports included; a module's
    import of the package it sits in (its own `__init__`) is not counted."""
    names = {_name(p): p for p in MODULES}
    graph = {}
    for name, path in names.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in names else base for a in node.names]
            edges |= {t for t in targets if t in names and t != name and not name.startswith(t + ".")}
        graph[name] = edges
    return graph


def find_circle(graph: dict[str, set[str]]) -> list[str] | None:
    """A circle of `graph` (a depth-first search), or None."""
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt, stack + [nxt])):
                return found
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node, [node])):
            return found
    return None


def test_no_import_circle():
    assert find_circle(_imports()) is None


def test_the_circle_finder_finds_a_circle():
    assert find_circle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_circle({"a": {"b"}, "b": set()}) is None


HISTORY = re.compile(r"\b(H100|H200|A100|V100|RTX ?\d{4}|Pallas|git history|[0-9a-f]{7,40} commit|"
                     r"commit [0-9a-f]{7,40})\b")


def _comments(text: str) -> list[tuple[int, str]]:
    """(line, text) of every comment and docstring line."""
    out = [(t.start[0], t.string) for t in tokenize.generate_tokens(io.StringIO(text).readline)
           if t.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                first = node.body[0].lineno
                out += [(first + i, line) for i, line in enumerate(doc.splitlines())]
    return out


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_comments_name_no_gpu_model_removed_kernel_or_commit(path):
    bad = [(n, line.strip()) for n, line in _comments(path.read_text(encoding="utf-8")) if HISTORY.search(line)]
    assert not bad, bad


def test_the_history_pattern_catches_what_it_should():
    assert HISTORY.search("measured on an H100 before the kernels went")
    assert HISTORY.search("(see commit 1a2b3c4)") and HISTORY.search("the Pallas kernel")
    assert not HISTORY.search("the paper's Table 1, 12 seeds x 100 episodes")
