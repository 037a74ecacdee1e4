"""``valun web``: the live GCS map in the browser (server.py: aiohttp + bus bridge;
state.py: the operator picture built from bus messages; static/: the page)."""
