"""Values as printed results show them: words and short numbers, not Python reprs."""

from __future__ import annotations


def in_words(value, *, mapping_separator: str = ", ") -> str:
    """Lists comma-separated, mappings as "name value", floats to 6 significant digits, nothing for None."""
    if isinstance(value, dict):
        return mapping_separator.join(f"{k} {in_words(v, mapping_separator=mapping_separator)}"
                                      for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return ", ".join(in_words(v, mapping_separator=mapping_separator) for v in value)
    if isinstance(value, float):
        return f"{value:g}"
    return "" if value is None else str(value)
