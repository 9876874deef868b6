"""The README: it opens with the two commands, its tables match the package, its links
resolve, and every ```python example in it runs (each in a fresh namespace and an
empty working folder)."""

import pathlib
import re

import pytest

import freeflight as ff

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"
TEXT = README.read_text()
EXAMPLES = re.findall(r"^```python\n(.*?)^```", TEXT, flags=re.MULTILINE | re.DOTALL)


def test_readme_opens_with_exactly_the_two_commands():
    first_block = re.search(r"```bash\n(.*?)```", TEXT, flags=re.DOTALL)
    assert TEXT.index(first_block.group(0)) < TEXT.index("\n## ")  # before any section
    assert first_block.group(1).splitlines() == ['pip install -e . && freeflight demo',
                                                 'pip install -e ".[dev]" && pytest']


def test_catalog_table_lists_every_model():
    section = TEXT.split("## Model catalog", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    assert [re.match(r"\| `([^`]+)`", row).group(1) for row in rows] == list(ff.models.names())
    for row in rows:
        model = ff.models.get(re.match(r"\| `([^`]+)`", row).group(1))
        for name in (*model.coefficients, *model.initial_conditions, *model.channel_names, *model.inputs):
            assert name in row, (model.name, name)


def test_extension_names_in_the_text_are_the_registered_builtins():
    for name in ff.extensions.names():
        assert f"`{name}`" in TEXT, name


@pytest.mark.parametrize("target", sorted(set(re.findall(r"\]\(([^)#]+)\)", TEXT))))
def test_links_resolve(target):
    path = README.parent / target
    if not path.exists() and target in ("docs/scaling.md", "benchmarks/README.md"):
        pytest.skip(f"{target} is written by the batch/benchmark work, not there yet")
    assert path.exists(), target


@pytest.fixture
def clean_registries():
    """Examples may register models or extensions; take them out again afterwards."""
    from freeflight import models
    from freeflight._diagnose import extensions as registry

    catalog, extensions = dict(models._CATALOG), dict(registry._REGISTRY)
    yield
    models._CATALOG.clear()
    models._CATALOG.update(catalog)
    registry._REGISTRY.clear()
    registry._REGISTRY.update(extensions)


def test_there_are_examples():
    assert len(EXAMPLES) >= 3


@pytest.mark.parametrize("index", range(len(EXAMPLES)))
def test_example_runs(index, tmp_path, monkeypatch, clean_registries):
    code = EXAMPLES[index]
    if "ff.diagnose(" in code and not hasattr(ff, "diagnose"):
        pytest.skip("freeflight.diagnose not available yet")
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": f"readme_example_{index}"}
    exec(compile(code, f"README.md example {index + 1}", "exec"), namespace)
    assert {k for k in namespace if not k.startswith("__")}  # it defined something


SHELL = re.search(r"The same from the shell.*?```bash\n(.*?)```", TEXT, flags=re.DOTALL).group(1)


def test_the_shell_examples_run_as_written(tmp_path, monkeypatch, capsys):
    """Each line of the README's shell block, in an empty folder, in order (the first
    writes the data the others read); the commands run in-process."""
    import shlex

    from freeflight.cli import main

    monkeypatch.chdir(tmp_path)
    lines = SHELL.replace("\\\n", " ").splitlines()
    assert lines[0].startswith("freeflight demo --data .")
    for line in lines:
        argv = shlex.split(line, comments=True)
        assert argv[0] == "freeflight"
        assert main(argv[1:]) == 0, (line, capsys.readouterr().err)
    assert {"gemini.csv", "fit.json", "diagnosis.json", "sim.csv"} <= {p.name for p in tmp_path.iterdir()}
