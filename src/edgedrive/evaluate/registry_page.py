"""A registered version's page in the MLflow UI, as a person sees it: headless Chromium (Debian's
``chromium`` + ``chromium-driver``, installed by ``scripts/dev test``) opens the page and returns its
text, optionally with a screenshot.

    python -m edgedrive.evaluate.registry_page --url http://127.0.0.1:5000 --model edgedrive-int8 --version 1 \\
        --screenshot reports/registry_version_page.png
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
# This machine's network is closed: without the background-networking flags Chromium keeps trying
# Google's hosts; a fresh profile per browser so no state carries over.
FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--window-size=1400,2200")


@contextlib.contextmanager
def browser() -> Iterator["selenium.webdriver.Chrome"]:  # noqa: F821
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    for path in (CHROMIUM, CHROMEDRIVER):
        if not Path(path).exists():
            raise FileNotFoundError(f"{path} not found: install Debian's chromium and chromium-driver (scripts/dev test does)")
    profile = tempfile.mkdtemp(prefix="edgedrive-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in (*FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def page_text(driver, url: str, wait_for: str, timeout: float = 60.0, reload: bool = False) -> str:
    """Open ``url`` and return the page's visible text once it contains ``wait_for`` (the MLflow UI is a
    single-page app that fills in after load); TimeoutError with what the page showed otherwise."""
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get(url)
    if reload:  # the same URL again: the single-page app only re-reads the server on a reload
        driver.refresh()
    try:
        WebDriverWait(driver, timeout).until(lambda d: wait_for in d.find_element(By.TAG_NAME, "body").text)
    except TimeoutException:
        shown = driver.find_element(By.TAG_NAME, "body").text
        raise TimeoutError(f"{url}: {wait_for!r} not on the page within {timeout:g} s; it shows: {shown[:1500]!r}") from None
    return driver.find_element(By.TAG_NAME, "body").text


def close_assistant(driver) -> None:
    """Close MLflow 3's assistant panel (open on a first visit), which takes a third of the page."""
    from selenium.webdriver.common.by import By

    for button in driver.find_elements(By.CSS_SELECTOR, '[data-component-id="mlflow.assistant.chat_panel.close"]'):
        button.click()


def version_url(base: str, model: str, version: str) -> str:
    return f"{base.rstrip('/')}/#/models/{model}/versions/{version}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m edgedrive.evaluate.registry_page", description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", required=True, help="the MLflow server, e.g. http://127.0.0.1:5000")
    parser.add_argument("--model", default="edgedrive-int8")
    parser.add_argument("--version", required=True)
    parser.add_argument("--screenshot", type=Path, help="PNG of the whole page")
    args = parser.parse_args(argv)
    with browser() as driver:
        text = page_text(driver, version_url(args.url, args.model, args.version), "Verdict")
        if args.screenshot:
            close_assistant(driver)
            height = driver.execute_script("return document.body.scrollHeight")
            driver.set_window_size(1400, max(1200, min(int(height) + 200, 6000)))
            args.screenshot.parent.mkdir(parents=True, exist_ok=True)
            driver.save_screenshot(str(args.screenshot))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
