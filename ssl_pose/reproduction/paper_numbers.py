"""Every number the paper publishes in Tables 1-12, transcribed from its .tex source.

Each table is a :class:`PaperTable`: its ``rows`` hold one tuple per row of the .tex, with the
numbers in the order they appear on that row (a cell such as ``96 / 96 / 4.44`` contributes
three numbers), and ``columns`` names each position. Percentages stay percentages and pixel
errors stay pixels, as printed; ``None`` marks a "---" cell. Du et al.'s columns are included
where the paper shows them (Tables 3, 9 and 10).

The paper's own numbers are kept as printed even where they do not agree with each other (e.g.
Table 6's Right Clasper F1 74.7 is not the harmonic mean of its 86.0 / 75.8).

Tables are numbered in the order the source defines them (docs/method.md section 9).
"""
from __future__ import annotations

import dataclasses

DU = "Du et al."


@dataclasses.dataclass(frozen=True)
class PaperTable:
    """One published table.

    Attributes:
      number: 1..12.
      label: its ``\\label{...}`` in the .tex.
      columns: a key per number of a row (tuples such as ``("seen", "precision")``).
      rows: row name (as printed) -> the row's numbers, ``len(columns)`` of them.
    """

    number: int
    label: str
    columns: tuple[tuple[str, ...], ...]
    rows: dict[str, tuple[float | None, ...]]

    def __post_init__(self):
        for name, values in self.rows.items():
            if len(values) != len(self.columns):
                raise ValueError(f"Table {self.number} row {name!r}: {len(values)} numbers for "
                                 f"{len(self.columns)} columns")

    def value(self, row: str, column: tuple[str, ...]) -> float | None:
        """The published number at ``row`` and ``column``; KeyError naming both if absent."""
        if row not in self.rows:
            raise KeyError(f"Table {self.number} has no row {row!r}; rows: {list(self.rows)}")
        if column not in self.columns:
            raise KeyError(f"Table {self.number} has no column {column!r}; "
                           f"columns: {list(self.columns)}")
        return self.rows[row][self.columns.index(column)]


def _cols(prefixes, metrics) -> tuple[tuple[str, ...], ...]:
    return tuple(tuple(p) + (m,) for p in prefixes for m in metrics)


PRF1 = ("precision", "recall", "f1", "rmse")
PR_RMSE = ("precision", "recall", "rmse")
F1_RMSE = ("f1", "rmse")

TABLE1 = PaperTable(
    1, "table: dataset_numbers",
    _cols([("endovis", "train"), ("endovis", "test"), ("rmit", "train"), ("rmit", "test")],
          ("labelled", "total")),
    {
        "Seq 1": (210, 1107, 80, 370, 201, 201, 201, 201),
        "Seq 2": (240, 1125, 76, 375, 111, 111, 111, 111),
        "Seq 3": (252, 1124, 76, 375, 265, 271, 266, 276),
        "Seq 4": (238, 1123, 76, 375, None, None, None, None),
        "Seq 5": (None, None, 301, 1500, None, None, None, None),
        "Seq 6": (None, None, 301, 1500, None, None, None, None),
        "Total": (940, 4479, 910, 4495, 577, 583, 578, 588),
    },
)

TABLE2 = PaperTable(
    2, "table:RMIT1",
    _cols([("Shaft",), ("Tip 1",), ("Tip 2",), ("Avr",)], ("mae",)),
    {
        "U-Net + augmentation": (5.9, 7.12, 5.57, 6.2),
        "U-Net + augmentation + attention": (3.79, 6.67, 4.72, 5.06),
        "U-Net + heavy augmentation + attention": (3.73, 5.98, 4.12, 4.61),
        "U-Net + heavy augmentation + attention + L2 regularization": (4.72, 6.63, 4.98, 5.44),
        "U-Net + heavy augmentation + attention + dropout": (3.81, 5.71, 4.4, 4.64),
        "U-Net + heavy augmentation + attention + dropout + noisy labels":
            (3.19, 5.59, 4.23, 4.34),
        "U-Net + heavy augmentation + attention + dropout + noisy labels + lrelu":
            (3.1, 6.59, 4.49, 4.73),
        "U-Net + heavy augmentation + attention + dropout + noisy labels + rlrelu":
            (2.8, 4.82, 4.17, 3.93),
    },
)

TABLE3 = PaperTable(
    3, "table:comp_4_point",
    _cols([("DAU-Net-64-3",), (DU,)], PR_RMSE),
    {
        "Tip1": (96, 96, 4.44, 99.13, 99.13, 5.26),
        "Tip2": (98.3, 98.3, 5.13, 97.58, 97.58, 4.61),
        "Shaft": (99.5, 99.5, 4.01, 94.12, 94.12, 4.93),
        "End": (92.4, 92.4, 5.68, 86.51, 86.51, 4.68),
        "Avr": (96.6, 96.6, 4.82, 94.3, 94.3, 4.87),
    },
)

TABLE4 = PaperTable(
    4, "table:Endovis1",
    (("map_mse",),),
    {
        "30% dropout": (0.002337,),
        "Dilated Conv": (0.003029,),
        "10% dropout": (0.002357,),
        "Random Swap": (0.002288,),
        "Elastic Disp.": (0.002302,),
    },
)

TABLE5 = PaperTable(
    5, "table:endovis2",
    _cols([("seen",), ("unseen",)], PRF1),
    {
        "Left Clasper": (95.6, 100, 97.8, 4.44, 58.0, 83.5, 68.5, 8.13),
        "Right Clasper": (99.7, 100, 99.9, 2.83, 90.7, 63.5, 74.7, 5.85),
        "Head": (99.7, 100, 99.9, 4.23, 95.1, 65.1, 77.3, 4.92),
        "Shaft": (100, 100, 100, 2.86, 99.4, 66.1, 79.4, 8.11),
        "End": (100, 100, 100, 5.93, 91.9, 56.1, 69.7, 7.13),
        "Avr": (99.1, 100, 99.5, 4.06, 87.0, 68.7, 73.9, 6.83),
    },
)

TABLE6 = PaperTable(
    6, "table:endovis4",
    _cols([("unseen",)], PRF1),
    {
        "Left Clasper": (61.6, 90.2, 73.2, 7.89),
        "Right Clasper": (86.0, 75.8, 74.7, 6.31),
        "Head": (83.4, 67.9, 74.9, 5.32),
        "Shaft": (94.8, 71.5, 81.5, 8.25),
        "End": (90.3, 64.0, 74.9, 7.70),
        "Avr": (82.8, 72.2, 76.1, 7.09),
    },
)

TABLE7 = PaperTable(
    7, "table:Endovis5",
    (("map_mse",),),
    {
        "VAT (ε = 1)": (0.002319,),
        "VAT (ε = 0.1)": (0.002295,),
        "VAT (ε = 10)": (0.002361,),
        "Pseudo-labeling": (0.002335,),
        "Mean teacher (ξ = 1)": (0.002428,),
        "Mean teacher (ξ = 0.1)": (0.002335,),
    },
)

_SSL = ("VAT", "Pseudo-labeling", "Mean Teacher")
TABLE8 = PaperTable(
    8, "table:endovis6",
    _cols([(g, m) for g in ("seen", "unseen") for m in _SSL], F1_RMSE),
    {
        "Left Clasper": (95.6, 4.48, 96.1, 3.97, 95.8, 5.34, 74.8, 9.43, 77.8, 7.57, 80.5, 8.87),
        "Right Clasper": (98.8, 2.94, 97.9, 2.22, 95.6, 6.99, 82.5, 6.15, 68.8, 6.39, 71.0, 6.28),
        "Head": (99.7, 3.43, 100, 3.54, 97.1, 3.58, 72.0, 4.50, 81.3, 4.89, 71.5, 5.15),
        "Shaft": (100, 3.61, 100, 3.28, 96.0, 2.90, 81.4, 7.98, 87.2, 8.24, 88.9, 9.48),
        "End": (100, 5.24, 99.9, 6.05, 99.1, 5.23, 83.0, 8.25, 82.3, 8.40, 85.6, 8.66),
        "Avr": (98.8, 3.94, 98.8, 3.81, 96.7, 4.81, 78.7, 7.26, 79.5, 7.10, 79.5, 7.69),
    },
)

TABLE9 = PaperTable(
    9, "table:endovis8",
    _cols([("Supervised",), ("Pseudo-labeling",), (DU,)], F1_RMSE),
    {
        "Left Clasper": (80.6, 6.67, 82.8, 6.63, 86.4, 5.03),
        "Right Clasper": (81.7, 5.58, 76.2, 5.39, 85.7, 5.40),
        "Head": (80.9, 5.19, 85.6, 4.56, 76.3, 6.55),
        "Shaft": (85.2, 7.25, 90.1, 7.32, 91.0, 8.63),
        "End": (81.4, 7.26, 86.4, 7.84, 77.3, 9.17),
        "Avr": (82.0, 6.39, 84.2, 6.35, 83.3, 6.96),
    },
)

TABLE10 = PaperTable(
    10, "table:comp_3_point",
    _cols([("DAU-Net-32-3",), (DU,)], PR_RMSE),
    {
        "Tip1": (95.3, 95.3, 4.97, 99.13, 99.13, 5.26),
        "Tip2": (97.9, 97.9, 4.78, 97.58, 97.58, 4.61),
        "Shaft": (100, 100, 3.83, 94.12, 94.12, 4.93),
        "Avr": (97.7, 97.7, 4.53, 96.9, 96.9, 4.93),
    },
)

TABLE11 = PaperTable(
    11, "table:endovis10",
    _cols([("seen",)], PRF1),
    {
        "Left Clasper": (92.5, 100, 96.1, 3.97),
        "Right Clasper": (95.9, 100, 97.9, 2.22),
        "Head": (100, 100, 100, 3.54),
        "Shaft": (100, 100, 100, 3.28),
        "End": (100, 99.7, 99.9, 6.05),
        "Avr": (97.7, 99.9, 98.8, 3.81),
    },
)

TABLE12 = PaperTable(
    12, "table:endovis9",
    _cols([("unseen",)], PRF1),
    {
        "Left Clasper": (63.8, 99.6, 77.8, 7.57),
        "Right Clasper": (66.8, 71.0, 68.8, 6.39),
        "Head": (86.2, 76.9, 81.3, 4.89),
        "Shaft": (97.3, 79.0, 87.2, 8.24),
        "End": (88.5, 77.0, 82.3, 8.40),
        "Avr": (80.5, 80.7, 79.5, 7.10),
    },
)

PAPER_TABLES: dict[int, PaperTable] = {t.number: t for t in (
    TABLE1, TABLE2, TABLE3, TABLE4, TABLE5, TABLE6, TABLE7, TABLE8, TABLE9, TABLE10, TABLE11,
    TABLE12)}


def paper_table(number: int) -> PaperTable:
    """The published Table ``number``; ValueError naming the valid numbers otherwise."""
    try:
        return PAPER_TABLES[number]
    except KeyError:
        raise ValueError(f"the paper has no Table {number}; expected 1..12") from None
