"""The training configs, packaged with the code (the repo's configs/ is this folder).

One file per dataset (highd, ngsim, apolloscape, sumo_highway, sumo_urban) and the
student LM's (student_smollm2); `common` holds the forecaster fields they share. Every
command line loads them by path or by name (cotdrive_jax.config_loader):

    python -m cotdrive_jax.train --config configs/highd.py:tiny --workdir /tmp/tiny
    python -m cotdrive_jax.train --config highd:tiny --workdir /tmp/tiny

Nothing is imported here: a config file is executed from its path when it is loaded.
"""
