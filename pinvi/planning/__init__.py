"""Planning with a mixture (the paper's §Planning): component overlaps and their graph (`overlap`, `graph`), a lazy
roadmap from a mixture (`roadmap`), and pinvi as OMPL's valid-state sampler (`ompl`, needs the optional `ompl`).

Layer: above problems/ and evaluation/, below figures and commands.
"""
