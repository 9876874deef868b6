"""The example notebooks run from top to bottom at full size, as a reader runs them, so
they cannot rot; and they are what `notebooks/build.py` writes.

Each notebook runs in its own kernel, two at a time (``FREEFLIGHT_NOTEBOOK_JOBS``). A
notebook whose prerequisites are not importable yet is skipped with the reason. These
are the slowest tests (a kernel start and several compilations each: about 8 minutes
of CPU at full size, 6.5 at the small size, on the 2-core machine), marked ``slow``;
the plain ``pytest`` that CI runs includes them. For a quicker loop:
``pytest -m "not slow"`` leaves them out, ``FREEFLIGHT_NOTEBOOK_SMALL=1`` runs them at
a small size, ``FREEFLIGHT_SKIP_NOTEBOOKS=1`` skips them.
"""

import asyncio
import importlib.util
import os
import pathlib

import pytest

import freeflight as ff

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

FOLDER = pathlib.Path(__file__).resolve().parents[1] / "notebooks"


def _synthesize():
    return hasattr(ff, "synthesize") or importlib.util.find_spec("freeflight._synthesize") is not None


PREREQUISITES = {  # notebook: [(available?, what is missing)]
    "01_linear_tricyclic": [(_synthesize, "freeflight.synthesize")],
    "02_gemini_four_flights": [],
    "03_variable_density": [(_synthesize, "freeflight.synthesize"),
                            (lambda: "tricyclic-density" in ff.models.names(), "the tricyclic-density model")],
    "04_rolling_trimmed_capsule": [(_synthesize, "freeflight.synthesize")],
    "05_find_the_hidden_effect": [(lambda: hasattr(ff, "diagnose"), "freeflight.diagnose")],
    "06_many_flights_with_vmap": [(_synthesize, "freeflight.synthesize"),
                                  (lambda: hasattr(ff, "fit_batch"), "freeflight.fit_batch")],
    "07_spark_range_six_dof": [(lambda: "six-dof" in ff.models.names(), "the six-dof model")],
}


def test_every_notebook_is_listed_built_by_the_generator_and_stored_with_outputs(tmp_path):
    """The committed notebooks' cells are what `build.py` writes, and they are stored
    executed at full size (``build.py --execute``): every code cell ran, without an
    error, and each notebook shows its figures."""
    spec = importlib.util.spec_from_file_location("build_notebooks", FOLDER / "build.py")
    build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build)
    written = build.build(tmp_path)
    assert sorted(p.stem for p in written) == sorted(PREREQUISITES)
    for path in written:
        committed = nbformat.read(FOLDER / path.name, as_version=4)
        assert build.cells_of(committed) == build.cells_of(nbformat.read(path, as_version=4)), \
            f"run python notebooks/build.py --execute ({path.name})"
        code = [cell for cell in committed.cells if cell.cell_type == "code"]
        assert all(cell.execution_count is not None for cell in code), f"{path.name} is stored unexecuted"
        outputs = [o for cell in code for o in cell.outputs]
        assert not [o for o in outputs if o.output_type == "error"], f"{path.name} is stored with an error"
        assert any("image/png" in o.get("data", {}) for o in outputs), f"{path.name} is stored without its figures"


def _missing(name):
    return [what for available, what in PREREQUISITES[name] if not available()]


SKIP_ALL = os.environ.get("FREEFLIGHT_SKIP_NOTEBOOKS") == "1"
# Kernels compile mostly on one core each: two at a time halve the wall time on two cores.
JOBS = int(os.environ.get("FREEFLIGHT_NOTEBOOK_JOBS", min(2, os.cpu_count() or 1)))
SMALL = os.environ.get("FREEFLIGHT_NOTEBOOK_SMALL") == "1"
KERNEL_ENV = {"FREEFLIGHT_NOTEBOOK_SMALL": "1" if SMALL else "0", "JAX_PLATFORMS": "cpu"}
# The kernels inherit $FREEFLIGHT_CACHE (tests/conftest.py): their `import freeflight`
# shares the run's compilation cache.


async def _execute_all(names, folder):
    gate = asyncio.Semaphore(JOBS)

    async def execute(name):
        async with gate:
            notebook = nbformat.read(FOLDER / f"{name}.ipynb", as_version=4)
            client = nbclient.NotebookClient(notebook, timeout=600, kernel_name="python3",
                                             resources={"metadata": {"path": str(folder)}})
            try:
                await client.async_execute()  # raises CellExecutionError (cell and traceback) on any error
            except Exception as error:  # reported by the notebook's own test
                return error
            return notebook

    return dict(zip(names, await asyncio.gather(*(execute(n) for n in names))))


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    """Every notebook whose prerequisites exist, executed (at full size unless
    ``FREEFLIGHT_NOTEBOOK_SMALL=1``)."""
    names = [n for n in sorted(PREREQUISITES) if not _missing(n)]
    saved = {k: os.environ.get(k) for k in KERNEL_ENV}
    os.environ.update(KERNEL_ENV)  # the kernels inherit it
    try:
        return asyncio.run(_execute_all(names, tmp_path_factory.mktemp("notebooks")))
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@pytest.mark.slow
@pytest.mark.skipif(SKIP_ALL, reason="FREEFLIGHT_SKIP_NOTEBOOKS=1")
@pytest.mark.parametrize("name", sorted(PREREQUISITES))
def test_notebook_runs(name, request):
    missing = _missing(name)
    if missing:
        pytest.skip(f"{name} needs {', '.join(missing)}, not available yet")
    notebook = request.getfixturevalue("executed")[name]
    if isinstance(notebook, Exception):
        pytest.fail(f"{name}: {notebook}", pytrace=False)
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    figures = [o for o in outputs if "image/png" in o.get("data", {})]
    assert figures, f"{name} drew no figure"
