"""Suite-wide pytest hooks."""

from __future__ import annotations

from collections.abc import Iterator

import pytest


@pytest.fixture
def torch_threads() -> Iterator[None]:
    """Loading a segmenter or training sets torch's process-wide thread count: put it back.
    Modules that do so use it for every test (`pytestmark = pytest.mark.usefixtures(...)`)."""
    import torch

    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Modules holding slow or browser tests first, each module's tests in their own order.

    `make test` spreads whole modules over the cores (pytest-xdist, `--dist loadfile`), handing
    them out in this order: the long modules start at once and the short ones fill in beside
    them, instead of one long module running alone at the end.
    """
    first_index: dict[str, int] = {}
    heavy: set[str] = set()
    for i, item in enumerate(items):
        module = item.nodeid.split("::", 1)[0]
        first_index.setdefault(module, i)
        if item.get_closest_marker("slow") or item.get_closest_marker("browser"):
            heavy.add(module)

    def key(item: pytest.Item) -> tuple[int, int]:
        module = item.nodeid.split("::", 1)[0]
        return (0 if module in heavy else 1, first_index[module])

    items.sort(key=key)  # stable: a module's tests keep their order
