"""The page in a real headless Chromium (Debian's chromium and chromium-driver, driven by
selenium) against the real server on a free local port: search by photo, the grid's top
hit, the match view, a drawn mask, the index tab. No browser is downloaded: without the
Debian packages the tests skip and say so (``.ci/run`` installs them). The indexes are SIFT
ones (OpenCV, milliseconds an image): the page does not depend on the feature method."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from dalf_retrieval.engine import IndexConfig, RetrievalEngine
from dalf_retrieval.samples import make_sample_collection
from dalf_retrieval.server import RetrievalService, ServerSettings
from dalf_retrieval.server.run import ServerThread

webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install -e '.[test]')")
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

pytestmark = pytest.mark.slow  # live servers and a headless browser

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
DRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage", "--window-size=1280,1000")


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    missing = [path for path in (CHROMIUM, DRIVER) if not Path(path).is_file()]
    if missing:
        pytest.skip(f"no headless browser: {' and '.join(missing)} not installed (apt-get install chromium chromium-driver)")
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = CHROMIUM
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def serve_sample_photos(root: Path, views: int):
    """The real server (uvicorn on a free port of 127.0.0.1) on a SIFT index of sample photos under ``root``."""
    make_sample_collection(root / "photos", objects_per_photo=2, views=views)
    with RetrievalEngine.create(root / "index", IndexConfig(method="sift", vocab_size=30, sample=1500)) as engine:
        engine.index_folder(root / "photos")
    settings = ServerSettings(root / "index", host="127.0.0.1", port=0, thumbnail_dir=root / "thumbnails")
    return ServerThread(settings, RetrievalService(settings))


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The server on an index of 8 photos, which tests only read."""
    root = tmp_path_factory.mktemp("site")
    with serve_sample_photos(root, views=2) as server:
        yield server, root / "photos"


def severe_console_errors(driver) -> list[str]:
    """What the page logged as errors (a script failing, a resource the CSP blocked)."""
    return [entry["message"] for entry in driver.get_log("browser") if entry["level"] == "SEVERE"]


def test_search_by_photo_then_the_match_view(browser, site):
    server, photos = site
    browser.get(server.url + "/")
    wait = WebDriverWait(browser, 60)
    wait.until(lambda d: "8 images" in d.find_element(By.ID, "index-badge").text)
    browser.find_element(By.ID, "image-input").send_keys(str(photos / "flower_1" / "view1.png"))
    wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#results .card")) == 8)
    cards = browser.find_elements(By.CSS_SELECTOR, "#results .card")
    assert cards[0].get_attribute("data-path") == "flower_1/view1.png"
    assert "flower_1" in cards[0].text and "verified" in cards[0].text and "#1" in cards[0].text
    assert cards[1].get_attribute("data-path") == "flower_1/view0.png"  # the object's other view
    wait.until(lambda d: d.execute_script("const i = document.querySelector('#results img'); return i.complete && i.naturalWidth > 0"))
    summary = browser.find_element(By.ID, "query-summary").text
    assert "8 hits" in summary and "keypoints" in summary

    cards[1].click()
    wait.until(lambda d: "verified matches" in d.find_element(By.ID, "match-info").text)
    assert browser.find_element(By.ID, "match-view").get_attribute("open") is not None
    verified = int(browser.find_element(By.ID, "match-info").text.split()[0])
    assert verified > 10 and f"{verified} verified" in cards[1].text
    assert browser.execute_script("return document.getElementById('match-canvas').width") > 256
    browser.find_element(By.ID, "match-close").click()
    assert severe_console_errors(browser) == []


def test_drawn_mask_narrows_the_query(browser, site):
    server, photos = site
    browser.get(server.url + "/")
    wait = WebDriverWait(browser, 60)
    browser.find_element(By.ID, "image-input").send_keys(str(photos / "china_0" / "view0.png"))
    wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#results .card"))
    whole = int(browser.find_element(By.ID, "query-summary").text.split(" · ")[1].split()[0])
    browser.find_element(By.ID, "draw-mask").click()
    canvas = browser.find_element(By.ID, "mask-canvas")
    ActionChains(browser).move_to_element_with_offset(canvas, -canvas.size["width"] // 4, 0).click_and_hold() \
        .move_by_offset(5, 10).move_by_offset(5, -20).release().perform()
    assert "mask: drawn" in browser.find_element(By.ID, "mask-state").text
    browser.find_element(By.ID, "search-button").click()
    wait.until(lambda d: d.find_element(By.ID, "query-summary").text.startswith("8 hits")
               and int(d.find_element(By.ID, "query-summary").text.split(" · ")[1].split()[0]) != whole)
    masked = int(browser.find_element(By.ID, "query-summary").text.split(" · ")[1].split()[0])
    assert 0 < masked < whole
    assert severe_console_errors(browser) == []


def test_by_object_view_and_groups_tab_show_what_the_api_answers(browser, site):
    import json
    import urllib.request

    server, photos = site
    browser.get(server.url + "/")
    wait = WebDriverWait(browser, 60)
    wait.until(lambda d: "8 images" in d.find_element(By.ID, "index-badge").text)
    browser.find_element(By.CSS_SELECTOR, "#answer-kind option[value=objects]").click()
    assert not browser.find_element(By.ID, "rerank").is_enabled()  # identify's settings are the engine's
    browser.find_element(By.ID, "image-input").send_keys(str(photos / "flower_1" / "view1.png"))
    wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#results .object"))
    rows = browser.find_elements(By.CSS_SELECTOR, "#results .object")
    assert rows[0].get_attribute("data-label") == "flower_1" and "✓ confident" in rows[0].text
    assert len(rows) == len({row.get_attribute("data-label") for row in rows}) == 4  # one row per object of the 4
    views = rows[0].find_elements(By.CSS_SELECTOR, ".card")
    assert {v.get_attribute("data-path") for v in views} == {"flower_1/view1.png", "flower_1/view0.png"}  # both its views
    assert "objects" in browser.find_element(By.ID, "query-summary").text
    views[1].click()  # a view opens its matches, as a hit does
    wait.until(lambda d: "verified match" in d.find_element(By.ID, "match-info").text)
    assert f"{int(browser.find_element(By.ID, 'match-info').text.split()[0])} verified" in views[1].text
    browser.find_element(By.ID, "match-close").click()

    answer = json.load(urllib.request.urlopen(server.url + "/api/groups"))
    browser.find_element(By.CSS_SELECTOR, "nav button[data-tab=groups]").click()
    wait.until(lambda d: "group" in d.find_element(By.ID, "groups-summary").text)
    shown = browser.find_elements(By.CSS_SELECTOR, "#groups .group")
    assert len(shown) == len(answer["groups"]) and answer["groups"], answer  # the two views of an object are linked
    for row, group in zip(shown, answer["groups"]):
        assert [c.get_attribute("data-path") for c in row.find_elements(By.CSS_SELECTOR, ".card")] == group["paths"]
    assert f"{answer['alone']} of 8 images" in browser.find_element(By.ID, "groups-summary").text
    assert severe_console_errors(browser) == []


def open_index_tab(browser, url: str, cards: int) -> WebDriverWait:
    """Load the page, open its Index tab and wait until the gallery shows ``cards`` images."""
    browser.get(url + "/")
    wait = WebDriverWait(browser, 60)
    browser.find_element(By.CSS_SELECTOR, "nav button[data-tab=index]").click()
    wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#gallery .card")) == cards)
    return wait


def test_index_tab(browser, site):
    server, _ = site
    wait = open_index_tab(browser, server.url, cards=8)
    table = browser.find_element(By.ID, "summary").text
    assert "images 8" in table and "method sift" in table and "server writes open" in table
    assert "(8)" in browser.find_element(By.ID, "gallery-total").text
    browser.find_element(By.CSS_SELECTOR, "nav button[data-tab=api]").click()
    wait.until(lambda d: "POST /api/query" in d.find_element(By.ID, "endpoints").text)
    assert severe_console_errors(browser) == []


@pytest.fixture
def writable_site(tmp_path):
    """A server of its own, on 4 photos, for a test that writes."""
    with serve_sample_photos(tmp_path, views=1) as server:
        yield server, tmp_path


def test_removal_updates_every_count_and_forms_empty_after_a_send(browser, writable_site):
    server, root = writable_site
    wait = open_index_tab(browser, server.url, cards=4)
    browser.find_element(By.CSS_SELECTOR, "#gallery .card button.remove").click()
    browser.switch_to.alert.accept()
    wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#gallery .card")) == 3 and "3 images" in d.find_element(By.ID, "index-badge").text)
    wait.until(lambda d: "images 3" in d.find_element(By.ID, "summary").text)
    assert "(3)" in browser.find_element(By.ID, "gallery-total").text  # no count left stale
    browser.find_element(By.ID, "upload-files").send_keys(str(root / "photos" / "china_0" / "view0.png"))
    browser.find_element(By.ID, "upload-folder").send_keys("again")
    browser.find_element(By.CSS_SELECTOR, "#upload-form button[type=submit]").click()
    wait.until(lambda d: "1 added" in d.find_element(By.ID, "message").text or "skipped" in d.find_element(By.ID, "message").text)
    assert browser.find_element(By.ID, "upload-folder").get_attribute("value") == ""
    assert browser.find_element(By.ID, "upload-files").get_attribute("value") == ""
    assert severe_console_errors(browser) == []


def test_a_refused_photo_disables_search_until_another_is_chosen(browser, site, tmp_path):
    import cv2
    import numpy as np

    server, photos = site
    flat = tmp_path / "flat.png"
    cv2.imwrite(str(flat), np.full((120, 160, 3), 128, np.uint8))  # no keypoints: 422
    browser.get(server.url + "/")
    wait = WebDriverWait(browser, 60)
    browser.find_element(By.ID, "image-input").send_keys(str(flat))
    wait.until(lambda d: "Choose another photo" in d.find_element(By.ID, "message").text)
    assert not browser.find_element(By.ID, "search-button").is_enabled()
    browser.find_element(By.ID, "new-photo").click()
    browser.find_element(By.ID, "image-input").send_keys(str(photos / "china_0" / "view0.png"))
    wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#results .card"))
    assert browser.find_element(By.ID, "search-button").is_enabled()


def test_cards_show_their_count_whatever_the_label_and_keep_their_ratio_whatever_the_photo(browser, tmp_path):
    import cv2

    make_sample_collection(tmp_path / "photos", objects_per_photo=2, views=2)
    long_label = tmp_path / "photos" / ("a folder whose name is far too long for any card of the grid " * 2).strip()
    long_label.mkdir()
    for view in (0, 1):  # a portrait photo (192 x 256, rotated) under a long label
        cv2.imwrite(str(long_label / f"view{view}.png"), cv2.rotate(cv2.imread(str(tmp_path / "photos" / "china_1" / f"view{view}.png")),
                                                                     cv2.ROTATE_90_CLOCKWISE))
    with RetrievalEngine.create(tmp_path / "index", IndexConfig(method="sift", vocab_size=30, sample=1500)) as engine:
        engine.index_folder(tmp_path / "photos")
    settings = ServerSettings(tmp_path / "index", host="127.0.0.1", port=0, thumbnail_dir=tmp_path / "thumbnails")
    with ServerThread(settings, RetrievalService(settings)) as server:
        browser.set_window_size(900, 1000)  # four narrow cards a row
        try:
            browser.get(server.url + "/")
            wait = WebDriverWait(browser, 60)
            wait.until(lambda d: "10 images" in d.find_element(By.ID, "index-badge").text)
            browser.find_element(By.ID, "image-input").send_keys(str(long_label / "view1.png"))
            wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#results .card img")) == 10 and all(
                image.get_property("complete") for image in d.find_elements(By.CSS_SELECTOR, "#results .card img")))
            boxes = browser.execute_script("""return [...document.querySelectorAll('#results .card')].map(card => {
                const c = card.getBoundingClientRect(), v = card.querySelector('.verified').getBoundingClientRect(),
                      t = card.querySelector('.thumb').getBoundingClientRect();
                return {label: card.querySelector('.label').textContent, inside: v.left >= c.left && v.right <= c.right + 0.5,
                        ratio: t.width / t.height, height: c.height, top: c.top};
            })""")
        finally:
            browser.set_window_size(1280, 1000)
    assert any(box["label"].startswith("a folder whose name") for box in boxes)
    assert all(box["inside"] for box in boxes), boxes  # every count shown whole
    assert all(abs(box["ratio"] - 4 / 3) < 0.02 for box in boxes), boxes  # the portrait photo did not stretch its box
    rows = {}
    for box in boxes:
        rows.setdefault(round(box["top"]), []).append(box["height"])
    assert all(max(heights) - min(heights) < 30 for heights in rows.values()), rows  # nor its row
