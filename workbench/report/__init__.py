"""Reports: sections (text, tables, SVG figures, metrics) and their HTML/Markdown/JSON rendering."""
