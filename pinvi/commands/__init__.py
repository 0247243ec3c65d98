"""The sub-commands of `pinvi` (see `pinvi.cli`): each module registers its parsers (`add_parsers(sub,
with_help)`) and runs them (`run(args)`); `COMMANDS` maps the module names to the modules and dispatches on
`args.command`."""

from pinvi.commands import fit


class _Commands(dict):
    def run(self, args):
        for module in self.values():
            if args.command in module.NAMES:
                return module.run(args)
        raise ValueError(f"no module runs the command {args.command!r}")


COMMANDS = _Commands(fit=fit)

__all__ = ["COMMANDS"]
