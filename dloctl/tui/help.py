"""The key help, a modal screen any key closes; on a small terminal it wraps and scrolls, never cut."""

from __future__ import annotations

from textual import events
from textual.app import ComposeResult
from textual.containers import VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import Static

__all__ = ["HelpScreen"]


class HelpScreen(ModalScreen[None]):
    DEFAULT_CSS = """
    HelpScreen { align: center middle; }
    HelpScreen > VerticalScroll { width: 72; max-width: 100%; height: auto; max-height: 100%; border: round $accent;
                                  background: $surface; padding: 0 1; scrollbar-size-vertical: 1; }
    """

    def __init__(self, text: str) -> None:
        super().__init__()
        self.text = text

    def compose(self) -> ComposeResult:
        with VerticalScroll() as box:
            box.border_title = "keys"
            box.border_subtitle = "any key closes"
            yield Static(self.text, id="help-text")

    def on_mount(self) -> None:
        self.call_after_refresh(self._say_scroll)

    def _say_scroll(self) -> None:
        box = self.query_one(VerticalScroll)
        if box.max_scroll_y > 0:  # a terminal too small for the text: it scrolls, and says so
            box.border_subtitle = "up/down scroll, other keys close"

    def on_key(self, event: events.Key) -> None:
        event.stop()
        box = self.query_one(VerticalScroll)
        if event.key in ("up", "down", "pageup", "pagedown") and box.max_scroll_y > 0:
            {"up": box.scroll_up, "down": box.scroll_down, "pageup": box.scroll_page_up,
             "pagedown": box.scroll_page_down}[event.key](animate=False)
            return
        self.dismiss()
