"""``aerialmap rover``: the rover camera-image path (evaluate, classify, demo)."""

from __future__ import annotations

from pathlib import Path

import typer

rover_app = typer.Typer(
    name="rover",
    help="Terrain classification of rover camera images, window by window.",
    no_args_is_help=True,
)


def _classes(value: str | None) -> list[str] | None:
    return [c.strip() for c in value.split(",") if c.strip()] if value else None


@rover_app.command("evaluate")
def evaluate(
    train_images: Path = typer.Option(..., "--train-images", help="Folder of training images."),
    train_masks: Path = typer.Option(
        ..., "--train-masks", help="Folder of training label masks (same stems)."
    ),
    test_images: Path = typer.Option(..., "--test-images", help="Folder of test images."),
    test_masks: Path = typer.Option(..., "--test-masks", help="Folder of test label masks."),
    labels: str = typer.Option("ai4mars", "--labels", help="Label set: ai4mars, marsdata or a YAML file."),
    features: str = typer.Option("all", "--features", help="fs1, fs2, fs3, color, texture, all (or a+b)."),
    classifier: str = typer.Option("svm", "--classifier", help="kmeans, mog, svm or mlp."),
    out: Path = typer.Option(
        ..., "--out", help="Output folder (metrics.json, roc.png, confusion.png, model)."
    ),
    window: int = typer.Option(32, "--window", help="Window edge in pixels."),
    context: bool = typer.Option(False, "--context/--no-context", help="Add 3x3 neighbour-window means."),
    target: str = typer.Option("classes", "--target", help="classes, or navigable (two classes)."),
    classes: str = typer.Option(None, "--classes", help="Comma-separated subset of classes to evaluate."),
    seed: int = typer.Option(0, "--seed"),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
) -> None:
    """Train on labelled images, test on others; write metrics.json (+ ROC and confusion PNGs, model)."""
    from ..rover.evaluate import evaluate_tool
    from ..rover.features import FeatureConfig, parse_features

    parse_features(features)
    fc = FeatureConfig(features=features, window=window, context=context)
    m = evaluate_tool(
        train_images,
        train_masks,
        test_images,
        test_masks,
        labels=labels,
        features=fc,
        classifier=classifier,
        target=target,
        classes=_classes(classes),
        seed=seed,
        out=out,
        overwrite=overwrite,
    )
    pcs = ", ".join(f"{k} {v:.1f}" for k, v in m["per_class_accuracy"].items())
    typer.echo(
        f"mean class accuracy {m['mean_class_accuracy']:.1f} % ({pcs}); kappa {m['kappa']:.3f}; "
        f"wrote {out / 'metrics.json'}"
    )


@rover_app.command("classify")
def classify(
    images: list[Path] = typer.Argument(..., help="Rover images."),
    model: Path = typer.Option(..., "--model", help="model.joblib written by 'rover evaluate'."),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    vehicle: str = typer.Option(
        None,
        "--vehicle",
        help="Vehicle profile: a name in configs/vehicles (rover, ugv, ...) or a YAML file (default: rover).",
    ),
    gsd: float = typer.Option(None, "--gsd", help="Ground sampling distance, metres per pixel."),
    planner: str = typer.Option("wavefront", "--planner", help="Planner for the route, or 'none'."),
    overwrite: bool = typer.Option(False, "--overwrite"),
) -> None:
    """Classify images into class and cost grids (GeoTIFF without CRS), previews and a route."""
    from ..rover.evaluate import classify_tool

    res = classify_tool(
        images,
        model=model,
        out=out,
        vehicle=vehicle,
        gsd=gsd,
        planner=None if planner == "none" else planner,
        overwrite=overwrite,
    )
    typer.echo(f"classified {len(res)} image(s); wrote {out / 'summary.json'}")


@rover_app.command("demo")
def demo(
    out: Path = typer.Option(Path("rover_demo"), "--out", help="Output folder."),
    seed: int = typer.Option(0, "--seed"),
    scenes: int = typer.Option(3, "--scenes", min=1, help="Multi-sensor scenes for training (and for test)."),
    overwrite: bool = typer.Option(False, "--overwrite"),
) -> None:
    """Embedded scenes: texture path (k-means, wavefront route) and multi-sensor fusion, with metrics."""
    from ..rover.demo import demo_tool

    summary = demo_tool(out, seed=seed, scenes=scenes, overwrite=overwrite)
    typer.echo(summary["text"])


def register(app: typer.Typer) -> None:
    """Add the ``rover`` sub-commands to the main app."""
    app.add_typer(rover_app, name="rover")
