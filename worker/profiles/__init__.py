"""Bone profiles: which body parts to fit, between which bones, for a kind of character.

A profile is a CSV file (or an Excel workbook) with one row per part, ``Part Name, HeadBone,
TailBone``; it is read into a :class:`~worker.profiles.model.Profile`, resolved against a
:class:`~worker.core.rig.Skeleton` into :class:`~worker.core.fitting.PartSpec` objects, and the
best shipped profile for a skeleton is picked for ``--profile auto``. One module per step:

- :mod:`worker.profiles.model`: :class:`~worker.profiles.model.PartRow`,
  :class:`~worker.profiles.model.Profile`, :class:`~worker.profiles.model.ProfileInfo`;
- :mod:`worker.profiles.csv_io`: the CSV format (reading profiles and types files, writing);
- :mod:`worker.profiles.xlsx`: planners' workbooks (``capfit profiles template``);
- :mod:`worker.profiles.library`: the profile folders, the shipped profiles, loading by name;
- :mod:`worker.profiles.names`: bone-name normalisation and lookup among a skeleton's joints;
- :mod:`worker.profiles.matching`: resolving a profile and ranking profiles for a skeleton;
- :mod:`worker.profiles.overrides`: finding and applying an asset's overrides file (its models:
  :mod:`worker.contracts.overrides`).

Import from the defining module; this package re-exports nothing.
"""
