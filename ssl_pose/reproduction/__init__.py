"""Reproduction of the paper's tables: published numbers, run profiles, cached runs, layouts.

``paper_numbers`` holds every number of Tables 1-12 as printed; ``profiles`` the run sizes
(paper, quick, smoke); ``runs`` the run spec and its cached runner (through the train /
evaluate / pseudo-label commands); ``tables`` the declarative definitions of Tables 2-12;
``render`` the Markdown, CSV, LaTeX and JSON writers. The entry point is
``python -m experiments.tables``.
"""
