"""mkdocs hooks: the home page is the README; the API reference must cover the public API, and
every public object must be documented. The checks are warnings, which ``mkdocs build
--strict`` turns into a failed build."""

import inspect
import logging
import os
import re

log = logging.getLogger("mkdocs.plugins.rpsjax")


def _undocumented(name, obj):
    """The public object ``name`` and its public methods and properties that have no docstring."""
    missing = [] if inspect.getdoc(obj) else [name]
    if inspect.isclass(obj):
        for attr, value in vars(obj).items():
            if attr.startswith("_"):
                continue
            fn = value.fget if isinstance(value, property) else getattr(value, "__func__", value)
            if inspect.isfunction(fn) and not inspect.getdoc(fn):
                missing.append(f"{name}.{attr}")
    return missing


def _unannotated(name, obj):
    """The parameters of the public function ``name`` without a type annotation (and its return)."""
    if not inspect.isfunction(obj):
        return []
    sig = inspect.signature(obj)
    plain = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    missing = [p for p, v in sig.parameters.items() if v.annotation is inspect.Parameter.empty and v.kind not in plain]
    if sig.return_annotation is inspect.Signature.empty:
        missing.append("return")
    return [f"{name}({p})" for p in missing]


def _landing(config):
    """The README, its links made relative to docs/."""
    with open(os.path.join(os.path.dirname(config["docs_dir"]), "README.md"), encoding="utf-8") as f:
        text = f.read()
    return text.replace("](docs/", "](").replace("](CHANGELOG.md)", "](changelog.md)")


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri == "index.md":
        return _landing(config)
    if page.file.src_uri != "reference.md":
        return markdown
    import rpsjax

    listed = set(re.findall(r"^::: rpsjax\.(\w+)$", markdown, flags=re.M)) | set(
        re.findall(r"^\| `(\w+)` \|", markdown, flags=re.M)
    )
    for name in sorted(set(rpsjax.__all__) - listed):
        log.warning(f"reference.md: rpsjax.{name} is public (in rpsjax.__all__) but not in the API reference")
    for name in sorted(listed - set(rpsjax.__all__)):
        log.warning(f"reference.md: rpsjax.{name} is in the API reference but not public")
    for name in rpsjax.__all__:
        obj = getattr(rpsjax, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            for what in _undocumented(name, obj):
                log.warning(f"rpsjax.{what} has no docstring")
            for what in _unannotated(name, obj):
                log.warning(f"rpsjax.{what} has no type annotation")
    return markdown


def on_page_content(html, page, config, files):
    """The docstrings' Sphinx roles (``:func:`ids```) read as plain code in the rendered reference."""
    return re.sub(r":(?:func|class|attr|data|meth|mod|exc|obj):(?=<code>)", "", html)
