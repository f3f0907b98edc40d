"""A scene viewer in the browser: windows, a model's modes and the chain of thought.

    python -m cotdrive_jax.view --windows W [--text T] [--student S] [--workdir RUN] \
        [--split test] [--window ID] [--port 5006] [--no-browser]
    python -m cotdrive_jax.view --windows W ... --out page.html [--count 20] \
        [--window ID] [--lat left] [--lon keep] [--agent car] [--worst N]

Serves a Bokeh page (or writes one self-contained HTML file with `--out`) showing one
window at a time: lane lines, the target and its neighbours as oriented boxes, their
histories, the true future and constant velocity (dashed); with --workdir every predicted
mode (width and opacity by probability, the most probable highlighted) and the window's
errors; with --text the teacher's four dialogue turns, the final annotation and its
`Future:` points on the scene; with --student the student's annotation beside it.
Browse with previous / next / window id, filter by split, label, target type and "worst
N by error"; the URL names the view (?split=test&id=12&lat=left&worst=50).

    data.py   lazy reads: memory-mapped windows, label filters, text records by bisection
    model.py  a workdir's model (loaded in a background thread), cached sample errors
    page.py   one window -> plain payload -> the Bokeh layout
    app.py    sessions, the server, the static page
"""
