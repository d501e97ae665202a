"""The leaderboard page's explorer (eval.board_page), in a real headless Chromium.

A small board made as eval.leaderboard makes one (2 tasks x 2 policies x filter off/on,
each cell again under ``realism="field"`` and at 4 m/s on the sweep, 4 seeds a cell),
written as ``leaderboard.html`` and loaded from a ``file://`` URL: a sort header orders
the rows by their rates, the filters leave the matching rows, a click lists a cell's
episodes and figures.  The browser tests need Chromium, its driver and Selenium
(``apt-get install chromium chromium-driver``, ``pip install -e .[browser]``) and are
skipped without them; the page's self-containment is checked without a browser.
"""

from __future__ import annotations

import json
import os
import shutil
from html.parser import HTMLParser

import pytest

from eval import board_page, leaderboard
from eval.metrics import METRIC_KEYS
from hunt_env.tasks import REWARD_VERSION

F, T = "HuntForest-v0", "HuntTraverse-v0"
SEEDS = [1, 2, 3, 4]
TIMEOUT_S = 60.0
#: Successes out of the 4 seeds of each board cell; its field cell has one fewer, its
#: 4 m/s sweep cell two fewer (never below 0).
BOARD_SUCCESSES = {
    (F, "hunt", False): 3,
    (F, "hunt", True): 2,
    (F, "hover", False): 0,
    (F, "hover", True): 1,
    (T, "hunt", False): 2,
    (T, "hunt", True): 3,
    (T, "hover", False): 1,
    (T, "hover", True): 0,
}
#: The one episode that did not finish: Traverse, hover + filter, field, seed 3.
FAILED = (T, "hover", True, "field", 3)
BOOM = "RuntimeError: <boom> & more"


def _outcomes(successes: int) -> list[str]:
    """Per seed: ``successes`` successes, then crash and timeout in turn."""
    return ["success"] * successes + ["crash", "timeout"] * 2


def _record(spec, outcome: str, k: int) -> dict:
    """An episode record as eval.rollout writes it (metrics as eval.metrics names them)."""
    m = dict.fromkeys(METRIC_KEYS)
    m.update({flag: outcome == flag for flag in ("success", "crash", "timeout")})
    termination = {"success": "success", "crash": "collision", "timeout": "timeout"}[outcome]
    m.update(outcome=outcome, termination=termination, duration_s=10.0 + spec.seed + k / 10, steps=100)
    m.update({"min_clearance_m": 0.5 + 0.25 * spec.seed, "return": 1.0, "reward_version": REWARD_VERSION})
    return {"key": spec.key, "seed": spec.seed, "status": "ok", "error": None, "metrics": m, "wall_s": 1.0}


def _small_board():
    """The board's inputs to ``board_page``, made by eval.leaderboard's own functions from
    hand-made episode records, and each cell's records (``{cell: [record]}``)."""
    board = [leaderboard.Cell.make(env, policy, f, {"time_limit": 5.0}) for env, policy, f in BOARD_SUCCESSES]
    field = [
        leaderboard.Cell.make(c.env, c.policy, c.safety_filter, {**c.env_kwargs, "realism": "field"}) for c in board
    ]
    fast = {c: leaderboard.Cell.make(c.env, c.policy, c.safety_filter, {**c.env_kwargs, "speed": 4.0}) for c in board}
    sweep = {(c.env, c.label): [(2.0, c), (4.0, fast[c])] for c in board}
    records, episodes = {}, {}
    for k, (b, f, s) in enumerate(zip(board, field, fast.values())):
        base = BOARD_SUCCESSES[b.env, b.policy, b.safety_filter]
        for cell, successes in ((b, base), (f, max(base - 1, 0)), (s, max(base - 2, 0))):
            episodes[cell] = []
            for spec, outcome in zip(cell.specs(SEEDS, TIMEOUT_S), _outcomes(successes)):
                rec = _record(spec, outcome, k)
                if (cell.env, cell.policy, cell.safety_filter, cell.env_kwargs.get("realism"), spec.seed) == FAILED:
                    rec.update(status="failed", error=BOOM, metrics={**rec["metrics"], "outcome": None})
                records[spec.key] = rec
                episodes[cell].append(rec)
    summaries = {c: leaderboard._cell_summary(c, records, SEEDS, TIMEOUT_S) for c in episodes}
    overall = leaderboard._overall(board, records, SEEDS, TIMEOUT_S)
    sweep_rows = leaderboard._sweep_rows(sweep, summaries)
    table_i = leaderboard._table_i(summaries, board)
    field_rows = leaderboard._field_rows(board, field, records, SEEDS, TIMEOUT_S)
    run = board_page.BoardRun(
        suite="short",
        episodes=len(SEEDS),
        seed_range="1..4",
        env_kwargs={"time_limit": 5.0},
        safety_filter=True,
        command="python -m eval.leaderboard --out leaderboard/x",
        episode_count=len(records),
        invocations=[{"command": None, "wall_s": 12.0, "episodes_run": len(records)}],
        workers=2,
    )
    return (run, board, summaries, overall, sweep_rows, table_i, field_rows), episodes


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """``(path of leaderboard.html, its text, {cell: records})``."""
    inputs, episodes = _small_board()
    doc = board_page.board_page(*inputs, episodes=episodes).html(board_page.PAGE_TITLE)
    path = tmp_path_factory.mktemp("board") / "leaderboard.html"
    path.write_text(doc, encoding="utf-8")
    return str(path), doc, episodes


class _Collector(HTMLParser):
    """Every tag with its attributes, and the text of ``<script id="board-data">``."""

    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.data_blob = None
        self._in_data = False

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        self._in_data = tag == "script" and dict(attrs).get("id") == "board-data"

    def handle_endtag(self, tag):
        self._in_data = False

    def handle_data(self, data):
        if self._in_data:
            self.data_blob = (self.data_blob or "") + data


def test_the_page_is_one_file_that_loads_nothing(page):
    _, doc, episodes = page
    parsed = _Collector()
    parsed.feed(doc)
    urls = [a[k] for _, a in parsed.tags for k in ("src", "href", "action", "data") if a.get(k)]
    assert urls and all(u.startswith("data:image/png;base64,") for u in urls), urls
    assert not [t for t, a in parsed.tags if t in ("link", "iframe", "object", "embed")]
    assert not [a for t, a in parsed.tags if t == "script" and "src" in a]
    assert "http://" not in doc and "https://" not in doc and "@import" not in doc
    # The two plots once each: a cell's figure is the page's own image, not a copy.
    assert doc.count("data:image/png;base64,") == 2
    ids = {a["id"] for _, a in parsed.tags if "id" in a}
    wanted = {"board-data", "explore-table", "cell-details", "cell-episodes", "fig-success_rates", "fig-speed_sweep"}
    wanted |= set(board_page.EXPLORE_FILTERS) | {f"sort-{k}" for k in board_page.EXPLORE_COLUMNS}
    assert wanted <= ids, wanted - ids
    sorts = [a["data-sort"] for t, a in parsed.tags if t == "th" and "data-sort" in a]
    assert sorts == list(board_page.EXPLORE_COLUMNS)

    # The data: every cell (8 board, 8 field, 8 sweep), board cells first, in board order.
    assert "<boom>" not in doc  # the error's markup is escaped inside the script
    cells = json.loads(parsed.data_blob)["cells"]
    assert [c["id"] for c in cells] == list(range(24)) and len(episodes) == 24
    first = cells[0]
    assert (first["env"], first["task"], first["policy"], first["filter"]) == (F, "Forest", "hunt", False)
    assert (first["family"], first["privileged"], first["realism"], first["speed"]) == ("expert", False, "ideal", 2.0)
    assert first["success"]["rate"] == 0.75 and first["success"]["text"].startswith("0.75 [")
    assert first["figures"] == ["success_rates", "speed_sweep"] and first["n"] == 4
    assert [e["seed"] for e in first["episodes"]] == SEEDS
    assert first["episodes"][0] == {
        "seed": 1,
        "outcome": "success",
        "termination": "success",
        "time_s": 11.0,
        "min_clearance_m": 0.75,
        "error": None,
    }
    hover = next(c for c in cells if c["policy"] == "hover")
    assert hover["family"] == "baselines"
    field = [c for c in cells if c["realism"] == "field"]
    assert len(field) == 8 and all(c["figures"] == [] and c["speed"] == 2.0 for c in field)
    fast = [c for c in cells if c["speed"] == 4.0]
    assert len(fast) == 8 and all(c["figures"] == ["speed_sweep"] and c["realism"] == "ideal" for c in fast)
    failed = next(c for c in field if (c["env"], c["label"]) == (T, "hover + filter"))
    assert failed["episodes"][2] == {**failed["episodes"][2], "outcome": "failed", "error": BOOM}
    assert failed["success"]["rate"] == 0.0 and failed["crash"]["rate"] == 0.25


def test_the_family_of_a_policy_comes_from_its_spec():
    assert board_page.cell_family("hunt") == ("expert", False)
    assert board_page.cell_family('hunt:{"nmpc": {"cbf_rate": 3.0}}') == ("expert", False)
    assert board_page.cell_family("random") == ("baselines", False)
    assert board_page.cell_family("dagger:checkpoints/dagger_forest_ctbr.zip") == ("distilled students", False)
    assert board_page.cell_family("ppo-privileged:checkpoints/ppo_gt.zip") == ("PPO", True)


def test_a_page_without_episodes_lists_the_board_cells():
    (run, board, summaries, overall, sweep_rows, table_i, field_rows), _ = _small_board()
    doc = board_page.board_page(run, board, summaries, overall, sweep_rows, table_i, field_rows).html("t")
    parsed = _Collector()
    parsed.feed(doc)
    cells = json.loads(parsed.data_blob)["cells"]
    assert [(c["env"], c["label"]) for c in cells] == [(c.env, c.label) for c in board]
    assert all(c["episodes"] == [] and c["n"] == 4 for c in cells)


# --------------------------------------------------------------------------- in Chromium
def _chromium() -> tuple[str, str]:
    """The system Chromium and chromedriver, or a skip that says what is missing."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if browser is None or driver is None:
        missing = " and ".join(n for n, p in (("chromium", browser), ("chromedriver", driver)) if p is None)
        pytest.skip(f"no Chromium: {missing} not on PATH (apt-get install chromium chromium-driver)")
    return browser, driver


@pytest.fixture(scope="module")
def browser():
    binary, driver_path = _chromium()
    webdriver = pytest.importorskip("selenium.webdriver", reason="no Selenium: pip install -e .[browser]")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1400,1000",
    ):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    # Both paths given: Selenium Manager has nothing to look up, and offline it fetches nothing.
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SE_OFFLINE", "true")
        driver = webdriver.Chrome(service=Service(executable_path=driver_path), options=options)
    driver.implicitly_wait(0)
    yield driver
    driver.quit()


def _open(browser, page):
    browser.get("file://" + os.path.abspath(page[0]))
    return browser


def _rows(browser) -> list[dict[str, str]]:
    """The explorer's visible rows, column key -> text."""
    rows = browser.execute_script(
        "return Array.from(document.querySelectorAll('#explore-table tbody tr')).map(tr =>"
        " Object.fromEntries(Array.from(tr.cells).map(td => [td.dataset.col, td.textContent])));"
    )
    return rows


def _rate(text: str) -> float:
    return float(text.split(" ")[0])


def _js_errors(browser) -> list[str]:
    return [e["message"] for e in browser.get_log("browser") if e["level"] == "SEVERE"]


def test_a_sort_header_orders_the_rows_by_their_rates(browser, page):
    from selenium.webdriver.common.by import By

    _open(browser, page)
    before = _rows(browser)
    assert len(before) == 24 and browser.find_element(By.ID, "explore-count").text == "Showing 24 of 24 cells."
    assert [r["task"] for r in before[:8]] == ["Forest"] * 4 + ["Traverse"] * 4  # board order first

    browser.find_element(By.ID, "sort-success").click()
    ascending = _rows(browser)
    rates = [_rate(r["success"]) for r in ascending]
    assert rates == sorted(rates) and rates != [_rate(r["success"]) for r in before]
    # Equal rates keep board order: the first rows are the 0/4 cells as the board lists them.
    cells = json.loads(browser.find_element(By.ID, "board-data").get_attribute("textContent"))["cells"]
    expected = sorted(cells, key=lambda c: c["success"]["rate"])
    assert [(r["task"], r["policy"], r["filter"], r["realism"], r["speed"]) for r in ascending] == [
        (c["task"], c["policy"], "on" if c["filter"] else "off", c["realism"], f"{c['speed']:g}") for c in expected
    ]
    assert rates[0] == 0.0 and rates[-1] == 0.75
    assert browser.find_element(By.ID, "sort-success").get_attribute("aria-sort") == "ascending"

    browser.find_element(By.ID, "sort-success").click()  # again: descending
    descending = [_rate(r["success"]) for r in _rows(browser)]
    assert descending == sorted(rates, reverse=True)
    assert browser.find_element(By.ID, "sort-success").get_attribute("aria-sort") == "descending"

    browser.find_element(By.ID, "sort-crash").click()
    crashes = [_rate(r["crash"]) for r in _rows(browser)]
    assert crashes == sorted(crashes) and (crashes[0], crashes[-1]) == (0.25, 0.5)
    assert browser.find_element(By.ID, "sort-success").get_attribute("aria-sort") is None
    assert _js_errors(browser) == []


def test_filters_leave_the_matching_rows(browser, page):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    _open(browser, page)
    realism = Select(browser.find_element(By.ID, "filter-realism"))
    assert [o.text for o in realism.options] == ["all", "ideal", "field"]
    realism.select_by_value("field")
    rows = _rows(browser)
    assert len(rows) == 8 and {r["realism"] for r in rows} == {"field"}
    assert browser.find_element(By.ID, "explore-count").text == "Showing 8 of 24 cells."

    Select(browser.find_element(By.ID, "filter-task")).select_by_visible_text("Traverse")
    Select(browser.find_element(By.ID, "filter-family")).select_by_value("baselines")
    rows = _rows(browser)
    assert [(r["task"], r["policy"], r["filter"], r["success"].split(" ")[0]) for r in rows] == [
        ("Traverse", "hover", "off", "0.00"),
        ("Traverse", "hover", "on", "0.00"),
    ]
    Select(browser.find_element(By.ID, "filter-filter")).select_by_value("on")
    assert [(r["policy"], r["filter"], r["crash"].split(" ")[0]) for r in _rows(browser)] == [("hover", "on", "0.25")]

    # Back to every task and realism; 4 m/s leaves the sweep's fast cells.
    for sid in ("filter-task", "filter-family", "filter-filter", "filter-realism"):
        Select(browser.find_element(By.ID, sid)).select_by_value("")
    speed = Select(browser.find_element(By.ID, "filter-speed"))
    assert [o.text for o in speed.options] == ["all", "2", "4"]
    speed.select_by_value("4")
    rows = _rows(browser)
    assert len(rows) == 8 and {(r["speed"], r["realism"]) for r in rows} == {("4", "ideal")}
    # Two fewer successes than on the board, in board order.
    successes = [r["success"].split(" ")[0] for r in rows]
    assert successes == ["0.25", "0.00", "0.00", "0.00", "0.00", "0.25", "0.00", "0.00"]
    assert _js_errors(browser) == []


def test_a_click_lists_the_cells_episodes_and_figures(browser, page):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    _open(browser, page)
    details = browser.find_element(By.ID, "cell-details")
    assert not details.is_displayed()

    # Forest, hunt + filter (ideal, 2 m/s; the board's second cell): 2 successes of 4, on both figures.
    row = browser.find_element(By.CSS_SELECTOR, "#explore-table tbody tr[data-cell='1']")
    assert [td.text for td in row.find_elements(By.TAG_NAME, "td")][:6] == [
        "Forest", "hunt", "expert", "on", "ideal", "2"
    ]  # fmt: skip
    row.find_element(By.CSS_SELECTOR, "td[data-col='success']").click()
    assert details.is_displayed() and "selected" in row.get_attribute("class")
    assert browser.find_element(By.ID, "cell-details-title").text == "Forest: hunt + filter (ideal, 2 m/s)"
    episodes = [
        [td.text for td in tr.find_elements(By.TAG_NAME, "td")]
        for tr in browser.find_elements(By.CSS_SELECTOR, "#cell-episodes tbody tr")
    ]
    assert episodes == [
        ["1", "success", "success", "11.10", "0.75", ""],
        ["2", "success", "success", "12.10", "1.00", ""],
        ["3", "crash", "collision", "13.10", "1.25", ""],
        ["4", "timeout", "timeout", "14.10", "1.50", ""],
    ]
    figures = browser.find_elements(By.CSS_SELECTOR, "#cell-figures img")
    assert [f.get_attribute("data-figure") for f in figures] == ["success_rates", "speed_sweep"]
    source = browser.find_element(By.ID, "fig-speed_sweep").get_attribute("src")
    assert figures[1].get_attribute("src") == source and source.startswith("data:image/png;base64,")
    assert browser.execute_script("return document.querySelector('#cell-figures img').naturalWidth") > 0

    # A field cell with the failed episode: its error listed, no figure of its own.
    Select(browser.find_element(By.ID, "filter-realism")).select_by_value("field")
    Select(browser.find_element(By.ID, "filter-task")).select_by_value(T)
    Select(browser.find_element(By.ID, "filter-family")).select_by_value("baselines")
    Select(browser.find_element(By.ID, "filter-filter")).select_by_value("on")
    browser.find_element(By.CSS_SELECTOR, "#explore-table tbody tr td[data-col='policy']").click()
    assert browser.find_element(By.ID, "cell-details-title").text == "Traverse: hover + filter (field, 2 m/s)"
    rows = browser.find_elements(By.CSS_SELECTOR, "#cell-episodes tbody tr")
    assert [tr.get_attribute("data-seed") for tr in rows] == ["1", "2", "3", "4"]
    outcomes = [[td.text for td in tr.find_elements(By.TAG_NAME, "td")][1:3] for tr in rows]
    assert outcomes == [["crash", "collision"], ["timeout", "timeout"], ["failed", "collision"], ["timeout", "timeout"]]
    assert rows[2].find_elements(By.TAG_NAME, "td")[5].text == BOOM
    assert browser.find_elements(By.CSS_SELECTOR, "#cell-figures img") == []
    assert "No figure shows this cell" in browser.find_element(By.ID, "cell-figures").text
    assert _js_errors(browser) == []
