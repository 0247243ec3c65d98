"""The sub-commands of `pinvi` (see `pinvi.cli`): every module of this package that defines `NAMES` (the command
names it runs), `add_parsers(sub, with_help)` and `run(args)` is a sub-command; `COMMANDS` maps the module names
to the modules (in the order of `ORDER`, then alphabetical) and dispatches on `args.command`."""

import importlib
import pkgutil

ORDER = ("fit",)


class _Commands(dict):
    def run(self, args):
        for module in self.values():
            if args.command in module.NAMES:
                return module.run(args)
        raise ValueError(f"no module runs the command {args.command!r}")


def _discover():
    names = [m.name for m in pkgutil.iter_modules(__path__) if m.name != "common"]
    names.sort(key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER), n))
    found = _Commands()
    for name in names:
        module = importlib.import_module(f"{__name__}.{name}")
        if hasattr(module, "NAMES"):
            found[name] = module
    return found


COMMANDS = _discover()

__all__ = ["COMMANDS"]
