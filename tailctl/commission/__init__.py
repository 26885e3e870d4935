"""`tailctl commission DIR`: a new tail brought up in one command (issue 27).

The bring-up sequence that docs/training.md describes verb by verb (safety pre-check, the
paper protocol, train all, the paths protocol through the fresh models, the estimator
retrained, a tracking check), run into one folder stage by stage. Each stage is a sub-folder
written atomically with a ``done`` marker (`workdir`), so a rerun continues where the last
one stopped; the stages call the functions behind the existing verbs (`stages`), never
copies of them.
"""
