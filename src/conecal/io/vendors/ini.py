"""A tolerant reader of the ``key=value`` files of Nikon (.xtekct) and Bruker SkyScan (.log)."""

from __future__ import annotations

from pathlib import Path

from conecal.io.vendors.common import VendorFormatError

__all__ = ["IniFile", "read_vendor_text"]


def read_vendor_text(path) -> str:
    """A vendor's text file: UTF-8 when it is valid UTF-8, else Latin-1 (Windows software writes its code page).

    Raises
    ------
    OSError
    """
    data = Path(path).read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


class IniFile:
    """Sections of ``key=value`` lines; keys looked up case- and space-insensitively.

    A key given twice in one section with different values is an error (contradictory keys);
    lines without ``=`` (comments, ``# Begin of log file``) are skipped.
    """

    def __init__(self, path):
        self.path = Path(path)
        try:
            text = read_vendor_text(self.path)
        except OSError as exc:
            raise VendorFormatError(f"{self.path}: cannot read the file ({exc.strerror}); check the path") from None
        self.sections: dict[str, dict[str, tuple[str, str]]] = {}
        self.order: list[tuple[str, str]] = []
        current = ""
        self.sections[current] = {}
        for line in text.splitlines():
            s = line.strip().lstrip("\ufeff")
            if not s or s.startswith((";", "#")):
                continue
            if s.startswith("[") and s.endswith("]"):
                current = s[1:-1].strip().lower()
                self.sections.setdefault(current, {})
                continue
            if "=" not in s:
                continue
            key, value = s.split("=", 1)
            key, value = key.strip(), value.strip()
            norm = self.norm(key)
            sec = self.sections[current]
            if norm in sec and sec[norm][1] != value:
                raise VendorFormatError(f"{self.path}: key {key!r} appears twice in [{current}] with different values "
                                        f"({sec[norm][1]!r} and {value!r}); keep one")
            sec[norm] = (key, value)

    @staticmethod
    def norm(key: str) -> str:
        return "".join(key.lower().split()).replace("/", "")

    def get(self, key: str, section: str | None = None):
        """The value of ``key`` (in ``section``, or in any section if None), or None."""
        n = self.norm(key)
        secs = [section.lower()] if section is not None else list(self.sections)
        found = None
        for s in secs:
            sec = self.sections.get(s, {})
            if n in sec:
                if found is not None and found[1] != sec[n][1]:
                    raise VendorFormatError(f"{self.path}: key {key!r} has different values in two sections "
                                            f"({found[1]!r}, {sec[n][1]!r}); keep one")
                found = sec[n]
        return None if found is None else found[1]

    def has_section(self, section: str) -> bool:
        return section.lower() in self.sections
