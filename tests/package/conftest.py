"""The installed package is driven in the same Chromium as the browser tests."""

from tests.browser.conftest import browser, playwright_driver

__all__ = ["browser", "playwright_driver"]
