"""The shard set as a static HTML site (`python -m pipeline report OUT`; site.py says what is
where): one module a page kind, html.py the one way they write HTML."""
