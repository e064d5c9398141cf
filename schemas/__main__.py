"""`python -m schemas`: rewrite schemas/frames.md from the schema definitions."""

from schemas.markdown import MARKDOWN_PATH, render_markdown

MARKDOWN_PATH.write_text(render_markdown())
print(f"wrote {MARKDOWN_PATH}")
