"""Words of the synthetic kitchens: station kinds, keysteps, activities, captions.

(Over 500 lines because the keystep grammar below is one table of data.)

Every keystep is bound to one station kind and is written from a small grammar
(verb synonyms x object synonyms x location phrases). Its description is the
first choice of each; its rephrasings mix the synonyms and sentence frames
("heat oil in the skillet on the stove" / "warm up some oil in the frying pan
on the burner"). The words tie a keystep to its station's use (pan, skillet,
heat -> stove; wash, rinse -> sink), and every station kind has many keysteps,
so a keystep held out of training still shares vocabulary with seen keysteps
of the same station.

A few keysteps per activity may be done at either of two stations (`TWO_STATIONS`:
plates from the cabinet or off the table, a bowl from the cupboard or the dish
rack by the sink, scraps into the bin or down the sink, ...). Their description
names no place ("Get the plates"); each rephrasing names one of the two places
or none, and `Keystep.rephrasing_stations` says which.

Captions (for CLIP pretraining) describe what a frame shows -- the stations in
view, their colours, where they are in the image and what each is used for --
and never name a keystep.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

# ---------------------------------------------------------------------------
# Station kinds: names and words for what each is used for.
# ---------------------------------------------------------------------------

STATION_KINDS = (
    "stove",
    "sink",
    "fridge",
    "counter",
    "cabinet",
    "table",
    "microwave",
    "coffee_machine",
    "trash",
)

# Nouns a caption may use for a kind (first is canonical).
KIND_NOUNS = {
    "stove": ("stove", "cooktop", "range"),
    "sink": ("sink", "kitchen sink", "wash basin"),
    "fridge": ("fridge", "refrigerator"),
    "counter": ("counter with a cutting board", "chopping counter", "worktop with a cutting board"),
    "cabinet": ("tall cabinet", "pantry cupboard", "cupboard"),
    "table": ("dining table", "table", "kitchen table"),
    "microwave": ("microwave", "microwave oven"),
    "coffee_machine": ("coffee machine", "espresso machine", "coffee maker"),
    "trash": ("trash bin", "rubbish bin", "garbage can"),
}

# Phrases of use ("..., for frying and boiling in pans").
KIND_USES = {
    "stove": (
        "for heating pans and pots",
        "for frying and boiling",
        "where food is cooked in a skillet",
    ),
    "sink": ("for washing and rinsing", "with a tap for water", "where dishes are washed"),
    "fridge": ("where cold food is kept", "for milk, eggs and vegetables", "for chilled food"),
    "counter": (
        "for chopping and slicing",
        "for cutting vegetables with a knife",
        "for preparing food",
    ),
    "cabinet": ("for bowls, plates and spices", "where dishes are stored", "for storing dry food"),
    "table": ("for serving and eating", "where meals are served", "for setting plates"),
    "microwave": ("for reheating food", "for warming things up quickly", "for defrosting"),
    "coffee_machine": ("for brewing espresso", "for making coffee and steaming milk", "for coffee"),
    "trash": ("for throwing away scraps", "for waste and peels", "for rubbish"),
}

# ---------------------------------------------------------------------------
# Keysteps.
# ---------------------------------------------------------------------------

# Where each kind's keysteps happen (the location part of a sentence).
_LOC = {
    "stove": ("on the stove", "on the burner", "on the cooktop", "on the hob"),
    "sink": ("in the sink", "under the tap", "at the sink", "under the faucet"),
    "fridge": ("from the fridge", "from the refrigerator", "out of the fridge"),
    "counter": ("on the cutting board", "on the counter", "on the chopping board"),
    "cabinet": ("from the cabinet", "from the cupboard", "from the pantry shelf"),
    "table": ("at the table", "on the dining table", "on the kitchen table"),
    "microwave": ("in the microwave", "in the microwave oven"),
    "coffee_machine": ("with the coffee machine", "on the espresso machine", "at the coffee maker"),
    "trash": ("in the trash bin", "in the bin", "in the garbage can"),
}

# (kind, step_name, verbs, objects, locations or None for the kind's default,
#  activities that use it). The description is verbs[0] objects[0] locations[0].
# fmt: off
_STEPS = [
    # --- stove ---
    ("stove", "Heat the skillet", ("heat", "warm up", "preheat"),
     ("oil in the skillet", "some oil in the frying pan", "the pan with oil"), None,
     ("noodles", "omelette", "scrambled", "tomato_eggs")),
    ("stove", "Boil water", ("boil", "bring to the boil", "heat up"),
     ("water in a pot", "a pot of water", "water in the saucepan"), None,
     ("noodles", "pasta", "chai")),
    ("stove", "Cook the noodles", ("cook", "boil", "simmer"),
     ("the noodles in the pot", "the noodles in boiling water", "the noodle pot"), None,
     ("noodles",)),
    ("stove", "Add soy sauce", ("add", "pour", "splash"),
     ("soy sauce to the noodles in the skillet", "soy sauce over the noodles in the pan",
      "some soy sauce into the frying pan"), None, ("noodles",)),
    ("stove", "Stir-fry the vegetables", ("stir-fry", "fry", "saute"),
     ("the vegetables in the hot pan", "the veggies in the skillet",
      "the chopped vegetables in the wok"), None, ("noodles", "asian_salad")),
    ("stove", "Pour the eggs into the pan", ("pour", "tip", "add"),
     ("the beaten eggs into the hot skillet", "the egg mixture into the frying pan",
      "the whisked eggs into the pan"), None, ("omelette", "scrambled", "tomato_eggs")),
    ("stove", "Flip the omelette", ("flip", "turn over", "fold"),
     ("the omelette in the pan", "the omelette in the skillet with a spatula",
      "the eggs in the frying pan"), None, ("omelette",)),
    ("stove", "Stir the eggs", ("stir", "scramble", "keep stirring"),
     ("the eggs in the skillet", "the eggs in the pan with a spatula",
      "the egg mixture in the frying pan"), None, ("scrambled", "tomato_eggs")),
    ("stove", "Turn off the stove", ("turn off", "switch off", "shut off"),
     ("the burner under the pan", "the heat under the skillet", "the flame under the pot"), ("",),
     ("noodles", "omelette", "scrambled", "pasta", "tomato_eggs", "chai")),
    ("stove", "Simmer the chai", ("simmer", "gently boil", "heat"),
     ("the tea leaves and milk in a saucepan", "the chai in the pot",
      "the spiced milk tea in the saucepan"), None, ("chai",)),
    ("stove", "Toast the sesame seeds", ("toast", "dry-fry", "roast"),
     ("the sesame seeds in a dry pan", "the sesame seeds in the skillet",
      "sesame seeds in the frying pan"), None, ("asian_salad",)),
    ("stove", "Fry the tomatoes", ("fry", "saute", "cook"),
     ("the chopped tomatoes in the skillet", "the tomato pieces in the hot pan",
      "the tomatoes in the frying pan"), None, ("tomato_eggs",)),
    ("stove", "Cook the pasta", ("cook", "boil", "simmer"),
     ("the pasta in the pot", "the spaghetti in boiling water", "the pasta in the saucepan"), None,
     ("pasta",)),
    # --- sink ---
    ("sink", "Wash hands", ("wash", "rinse", "clean"),
     ("your hands", "both hands with soap", "your hands with water"), None,
     ("noodles", "omelette", "scrambled", "tomato_salad", "asian_salad", "greek_salad", "latte",
      "chai", "pasta", "tomato_eggs")),
    ("sink", "Rinse the vegetables", ("rinse", "wash", "clean"),
     ("the vegetables", "the veggies", "the fresh vegetables with water"), None,
     ("noodles", "asian_salad", "greek_salad")),
    ("sink", "Wash the tomatoes", ("wash", "rinse", "clean"),
     ("the tomatoes", "the ripe tomatoes", "the tomatoes with cold water"), None,
     ("tomato_salad", "greek_salad", "tomato_eggs")),
    ("sink", "Fill the pot with water", ("fill", "top up", "run water into"),
     ("the pot with water", "the saucepan", "the cooking pot with tap water"),
     ("from the faucet", "at the sink", "from the tap"), ("noodles", "pasta", "chai")),
    ("sink", "Drain the noodles", ("drain", "strain", "pour off the water from"),
     ("the noodles in a colander", "the cooked noodles", "the noodles through a strainer"), None,
     ("noodles",)),
    ("sink", "Drain the pasta", ("drain", "strain", "pour off the water from"),
     ("the pasta in a colander", "the cooked pasta", "the spaghetti through a strainer"), None,
     ("pasta",)),
    ("sink", "Rinse the pan", ("rinse", "wash", "scrub"),
     ("the dirty pan", "the used skillet", "the frying pan with water"), None,
     ("omelette", "scrambled", "tomato_eggs")),
    ("sink", "Wash the cutting board", ("wash", "rinse", "scrub"),
     ("the knife and the cutting board", "the chopping board and knife",
      "the cutting board with soap"), ("under running water", "in the sink", "under the tap"),
     ("tomato_salad", "asian_salad", "greek_salad")),
    ("sink", "Fill the kettle", ("fill", "top up", "run water into"),
     ("the kettle with water", "the kettle", "the water kettle"), ("at the sink", "from the tap"),
     ("chai", "latte")),
    ("sink", "Rinse the lettuce", ("rinse", "wash", "clean"),
     ("the lettuce leaves", "the lettuce", "the salad leaves with water"), None,
     ("greek_salad", "asian_salad")),
    ("sink", "Wipe hands with a kitchen towel", ("wipe", "dry", "pat dry"),
     ("your hands with a kitchen towel", "your wet hands on the towel", "hands with a dish towel"),
     ("by the sink", "next to the sink", "at the sink"),
     ("noodles", "omelette", "tomato_salad", "greek_salad")),
    # --- fridge ---
    ("fridge", "Get the eggs", ("take", "get", "grab"),
     ("the eggs", "a carton of eggs", "two eggs"), ("out of the fridge", "from the refrigerator"),
     ("omelette", "scrambled", "tomato_eggs")),
    ("fridge", "Get the milk", ("take", "get", "grab"),
     ("the milk", "a bottle of cold milk", "the milk carton"),
     ("out of the fridge", "from the refrigerator"), ("latte", "chai", "scrambled")),
    ("fridge", "Get vegetables from the fridge", ("take", "get", "grab"),
     ("the vegetables", "the chilled vegetables", "the salad vegetables"), None,
     ("noodles", "tomato_salad", "asian_salad", "greek_salad")),
    ("fridge", "Put the milk back", ("put back", "return", "put away"),
     ("the milk", "the milk bottle", "the cold milk"), ("in the fridge", "into the refrigerator"),
     ("latte", "chai")),
    ("fridge", "Get the butter", ("take", "get", "grab"),
     ("the butter", "a block of butter", "the cold butter"), None, ("omelette", "scrambled")),
    ("fridge", "Get the cheese", ("take", "get", "grab"),
     ("the feta cheese", "the cheese", "a block of feta"), None, ("greek_salad", "omelette")),
    ("fridge", "Put away the leftovers", ("put away", "store", "put"),
     ("the leftovers", "the leftover food", "the remaining ingredients"),
     ("in the fridge", "in the refrigerator", "into the fridge to keep cold"),
     ("noodles", "pasta", "tomato_salad", "greek_salad")),
    ("fridge", "Get the cucumber", ("take", "get", "grab"),
     ("the cucumber", "a fresh cucumber", "the chilled cucumber"), None,
     ("tomato_salad", "greek_salad", "asian_salad")),
    # --- counter ---
    ("counter", "Chop the onion", ("chop", "cut", "dice"),
     ("the onion", "an onion with the knife", "the onion into small pieces"), None,
     ("noodles", "omelette", "tomato_eggs", "pasta")),
    ("counter", "Slice the tomatoes", ("slice", "cut", "chop"),
     ("the tomatoes", "the tomatoes with a knife", "the tomatoes into wedges"), None,
     ("tomato_salad", "greek_salad", "tomato_eggs")),
    ("counter", "Dice the cucumber", ("dice", "chop", "cut"),
     ("the cucumber", "the cucumber with the knife", "the cucumber into cubes"), None,
     ("tomato_salad", "greek_salad", "asian_salad")),
    ("counter", "Crack the eggs", ("crack", "break", "open"),
     ("the eggs into a bowl", "two eggs into the mixing bowl", "the eggs over a bowl"),
     ("on the counter", "on the worktop"), ("omelette", "scrambled", "tomato_eggs")),
    ("counter", "Whisk the eggs", ("whisk", "beat", "mix"),
     ("the eggs in a bowl", "the eggs with a fork", "the cracked eggs in the mixing bowl"),
     ("on the counter", "on the worktop"), ("omelette", "scrambled", "tomato_eggs")),
    ("counter", "Mince the garlic", ("mince", "finely chop", "crush"),
     ("the garlic", "the garlic cloves with the knife", "a clove of garlic"), None,
     ("noodles", "asian_salad", "pasta")),
    ("counter", "Shred the lettuce", ("shred", "cut", "slice"),
     ("the lettuce into strips", "the lettuce with a knife", "the salad leaves"), None,
     ("asian_salad", "greek_salad")),
    ("counter", "Mix the dressing", ("mix", "stir together", "whisk"),
     ("the salad dressing in a small bowl", "the dressing", "oil and vinegar for the dressing"),
     ("on the counter", "on the worktop"), ("tomato_salad", "asian_salad", "greek_salad")),
    ("counter", "Toss the salad", ("toss", "mix", "combine"),
     ("the salad in the big bowl", "the salad with the dressing",
      "the chopped vegetables in the salad bowl"), ("on the counter", "on the worktop"),
     ("tomato_salad", "asian_salad", "greek_salad")),
    ("counter", "Grate the ginger", ("grate", "shred", "mince"),
     ("the ginger", "a piece of fresh ginger", "the ginger root"), None, ("asian_salad", "chai")),
    ("counter", "Slice the spring onions", ("slice", "chop", "cut"),
     ("the spring onions", "the green onions with the knife", "the scallions"), None,
     ("noodles", "asian_salad", "omelette")),
    ("counter", "Peel the carrot", ("peel", "scrape", "skin"),
     ("the carrot", "the carrot with a peeler", "a carrot"),
     ("over the cutting board", "on the counter"), ("asian_salad", "noodles")),
    # --- cabinet ---
    ("cabinet", "Get a bowl", ("get", "take", "grab"), ("a mixing bowl", "a bowl", "a large bowl"),
     None, ("omelette", "scrambled", "tomato_salad", "asian_salad", "greek_salad")),
    ("cabinet", "Get the plates", ("get", "take", "grab"),
     ("two plates", "the dinner plates", "a plate"), ("out of the cupboard", "from the cabinet"),
     ("noodles", "omelette", "scrambled", "pasta", "tomato_eggs")),
    ("cabinet", "Get the spices", ("get", "take", "grab"),
     ("the salt and pepper", "the spice jars", "the seasoning"),
     ("from the spice cabinet", "from the cupboard"),
     ("noodles", "omelette", "scrambled", "pasta", "tomato_eggs")),
    ("cabinet", "Get the noodles", ("get", "take", "grab"),
     ("the packet of noodles", "the dry noodles", "a pack of noodles"),
     ("from the pantry cupboard", "from the cabinet"), ("noodles",)),
    ("cabinet", "Get the pasta", ("get", "take", "grab"),
     ("the packet of pasta", "the dry spaghetti", "a box of pasta"),
     ("from the pantry cupboard", "from the cabinet"), ("pasta",)),
    ("cabinet", "Get a mug", ("get", "take", "grab"), ("a mug", "a coffee cup", "a tea cup"),
     ("out of the cupboard", "from the cabinet"), ("latte", "chai")),
    ("cabinet", "Get the olive oil", ("get", "take", "grab"),
     ("the olive oil", "the bottle of olive oil", "the cooking oil"), None,
     ("greek_salad", "tomato_salad", "pasta", "omelette")),
    ("cabinet", "Get the tea leaves", ("get", "take", "grab"),
     ("the tea leaves", "the jar of black tea", "the chai spices"), None, ("chai",)),
    ("cabinet", "Put the spices away", ("put away", "put back", "return"),
     ("the spices", "the spice jars", "the salt and pepper"), ("in the cabinet", "in the cupboard"),
     ("noodles", "omelette", "pasta", "tomato_eggs")),
    ("cabinet", "Get the sugar", ("get", "take", "grab"),
     ("the sugar", "the sugar jar", "some sugar"), ("from the cupboard", "from the cabinet"),
     ("latte", "chai")),
    # --- table ---
    ("table", "Serve the noodles", ("serve", "put", "bring"),
     ("the noodles on a plate", "the bowl of noodles", "the finished noodles"), None, ("noodles",)),
    ("table", "Set the table", ("set", "lay out", "arrange"),
     ("the plates and forks", "the cutlery and plates", "the table settings"),
     ("on the table", "at the table"), ("noodles", "omelette", "scrambled", "pasta")),
    ("table", "Serve the omelette", ("serve", "put", "bring"),
     ("the omelette on a plate", "the folded omelette", "the finished omelette"), None,
     ("omelette",)),
    ("table", "Serve the salad", ("serve", "bring", "put"),
     ("the salad bowl", "the salad", "the finished salad"), None,
     ("tomato_salad", "asian_salad", "greek_salad")),
    ("table", "Wipe the table", ("wipe", "clean", "wipe down"),
     ("the dining table", "the table top", "the table"), ("with a cloth", "with a damp cloth"),
     ("noodles", "tomato_salad", "latte", "scrambled")),
    ("table", "Serve the latte", ("serve", "put", "bring"),
     ("the cup of latte", "the latte", "the coffee"), None, ("latte",)),
    ("table", "Serve the scrambled eggs", ("serve", "put", "bring"),
     ("the scrambled eggs", "the plate of scrambled eggs", "the eggs"), None,
     ("scrambled", "tomato_eggs")),
    ("table", "Serve the pasta", ("serve", "put", "bring"),
     ("the pasta", "the plate of spaghetti", "the bowl of pasta"), None, ("pasta",)),
    ("table", "Serve the chai", ("serve", "put", "bring"),
     ("the cup of chai", "the tea", "the mug of milk tea"), None, ("chai",)),
    # --- microwave ---
    ("microwave", "Warm the milk", ("warm", "heat", "warm up"),
     ("the milk", "a cup of milk", "the milk jug"), None, ("latte", "chai")),
    ("microwave", "Reheat the leftovers", ("reheat", "warm up", "heat"),
     ("the leftovers", "yesterday's food", "the leftover rice"), None, ("noodles", "pasta")),
    ("microwave", "Melt the butter", ("melt", "soften", "warm"),
     ("the butter", "a knob of butter", "the butter in a small dish"), None,
     ("omelette", "scrambled")),
    ("microwave", "Defrost the vegetables", ("defrost", "thaw", "unfreeze"),
     ("the frozen vegetables", "the frozen peas", "the frozen veggies"), None,
     ("noodles", "pasta", "tomato_eggs")),
    ("microwave", "Warm the plate", ("warm", "heat", "warm up"),
     ("the serving plate", "the plate", "the dish"), None, ("omelette", "pasta")),
    ("microwave", "Heat water in the microwave", ("heat", "warm", "boil"),
     ("a mug of water", "some water in a cup", "water in a mug"), None, ("chai",)),
    # --- coffee machine ---
    ("coffee_machine", "Brew espresso", ("brew", "pull", "make"),
     ("a shot of espresso", "the espresso", "a strong coffee"), None, ("latte",)),
    ("coffee_machine", "Steam the milk", ("steam", "froth", "foam"),
     ("the milk", "the milk with the steam wand", "milk in the jug"), None, ("latte",)),
    ("coffee_machine", "Grind the coffee beans", ("grind", "mill", "crush"),
     ("the coffee beans", "fresh coffee beans", "the beans"),
     ("in the coffee machine", "with the grinder"), ("latte",)),
    ("coffee_machine", "Pour the latte", ("pour", "top up", "add"),
     ("the steamed milk over the espresso", "the foamed milk into the coffee",
      "the milk into the cup"), None, ("latte",)),
    ("coffee_machine", "Clean the steam wand", ("clean", "wipe", "purge"),
     ("the steam wand", "the milk wand of the coffee machine", "the frother"), ("",), ("latte",)),
    ("coffee_machine", "Fill the coffee machine with water", ("fill", "top up", "refill"),
     ("the water tank of the coffee machine", "the coffee machine's tank",
      "the espresso machine with water"), ("",), ("latte",)),
    ("coffee_machine", "Brew hot water for tea", ("brew", "run", "dispense"),
     ("hot water for the tea", "hot water into the mug", "boiling water for tea"), None, ("chai",)),
    # --- trash ---
    ("trash", "Throw away the eggshells", ("throw away", "toss", "discard"),
     ("the eggshells", "the broken eggshells", "the egg shells"), None,
     ("omelette", "scrambled", "tomato_eggs")),
    ("trash", "Throw away the vegetable scraps", ("throw away", "toss", "discard"),
     ("the vegetable peels", "the vegetable scraps", "the peelings"), None,
     ("noodles", "tomato_salad", "asian_salad", "greek_salad", "tomato_eggs")),
    ("trash", "Throw away the packaging", ("throw away", "toss", "discard"),
     ("the noodle packaging", "the empty wrapper", "the plastic packaging"), None,
     ("noodles", "pasta")),
    ("trash", "Empty the coffee grounds", ("empty", "knock out", "dump"),
     ("the used coffee grounds", "the coffee puck", "the old grounds"), None, ("latte",)),
    ("trash", "Throw away the paper towel", ("throw away", "toss", "discard"),
     ("the used paper towel", "the paper towel", "the dirty napkin"), None,
     ("omelette", "chai", "latte", "greek_salad")),
]
# fmt: on

# Keysteps a person does at either of two stations: name -> (second station kind, the
# location phrases there). Each activity has one to three of them (`_check_activities`).
TWO_STATIONS = {
    "Get the plates": ("table", ("from the table", "off the dining table")),
    "Get a bowl": ("sink", ("from the dish rack by the sink", "from the drying rack at the sink")),
    "Throw away the vegetable scraps": (
        "sink",
        ("down the sink", "into the waste disposal of the sink"),
    ),
    "Get the spices": ("counter", ("from the spice rack on the counter", "from the worktop")),
    "Get a mug": (
        "coffee_machine",
        ("from the top of the coffee machine", "from the cup rack by the espresso machine"),
    ),
    "Get the sugar": (
        "coffee_machine",
        ("from beside the coffee machine", "from the tray by the espresso machine"),
    ),
    "Get the olive oil": (
        "counter",
        ("from the counter", "from beside the cutting board"),
    ),
}

# Sentence frames for rephrasings: {v} verb, {o} object, {l} location.
_FRAMES = (
    "{v} {o} {l}",
    "{v} {o} {l}",
    "now {v} {o} {l}",
    "{l}, {v} {o}",
    "go and {v} {o} {l}",
    "you need to {v} {o} {l}",
    "time to {v} {o} {l}",
    "{v} {o}",
)


@dataclasses.dataclass(frozen=True)
class Keystep:
    unique_id: int
    kind: str
    name: str
    description: str
    rephrasings: tuple[str, ...]
    activities: tuple[str, ...]
    stations: tuple[str, ...]  # the station kinds it may be done at; the first is `kind`
    rephrasing_stations: tuple[str | None, ...]  # the kind each rephrasing names, or None

    def rephrasings_at(self, station_kind: str) -> tuple[str, ...]:
        """The rephrasings that fit the step done at `station_kind` (name it or no place)."""
        return tuple(
            r
            for r, s in zip(self.rephrasings, self.rephrasing_stations, strict=True)
            if s is None or s == station_kind
        )


def _sentence(text: str) -> str:
    text = " ".join(text.split()).strip(" ,")
    return text[0].upper() + text[1:] if text else text


def _stable_rng(*parts) -> np.random.Generator:
    """A generator seeded by the text of `parts`: the same words on every run and machine."""
    digest = hashlib.sha256("/".join(map(str, parts)).encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def _build_keysteps(n_rephrasings: int = 6) -> tuple[Keystep, ...]:
    out = []
    for i, (kind, name, verbs, objects, locs, activities) in enumerate(_STEPS):
        places = {kind: locs if locs is not None else _LOC[kind]}
        if name in TWO_STATIONS:
            second, second_locs = TWO_STATIONS[name]
            places[second] = second_locs
        stations = tuple(places)
        # A two-station step's description names neither place.
        where = f" {places[kind][0]}" if len(stations) == 1 else ""
        description = _sentence(f"{verbs[0]} {objects[0]}{where}")
        rng = _stable_rng("keystep", name)
        seen, drawn, named = {description.lower()}, [], []
        # Draw combinations until there are enough distinct ones; the grammar
        # always has many more than needed (>= 3 x 3 x 1 x 8). A two-station
        # step's rephrasings take their places from its stations in turn.
        for _ in range(500):
            frame = _FRAMES[rng.integers(len(_FRAMES))]
            verb = verbs[rng.integers(len(verbs))]
            obj = objects[rng.integers(len(objects))]
            station = stations[len(drawn) % len(stations)]
            loc = places[station][rng.integers(len(places[station]))]
            sentence = _sentence(frame.format(v=verb, o=obj, l=loc))
            if sentence.lower() not in seen:
                seen.add(sentence.lower())
                drawn.append(sentence)
                named.append(station if "{l}" in frame and loc else None)
            if len(drawn) == n_rephrasings:
                break
        out.append(
            Keystep(
                10000 + i,
                kind,
                name,
                description,
                tuple(drawn),
                tuple(activities),
                stations,
                tuple(named),
            )
        )
    return tuple(out)


KEYSTEPS: tuple[Keystep, ...] = _build_keysteps()
KEYSTEP_BY_NAME = {k.name: k for k in KEYSTEPS}
assert len(KEYSTEP_BY_NAME) == len(KEYSTEPS), "keystep names must be unique"

# ---------------------------------------------------------------------------
# Activities (Ego-Exo4D cooking scenario names) and their recipes.
# ---------------------------------------------------------------------------

# key -> (scenario name, recipe in order). A take draws an ordered subset of its
# activity's recipe, then repeats one or two steps.
# fmt: off
ACTIVITIES = {
    "noodles": ("Cooking Noodles", [
        "Wash hands", "Get the noodles", "Fill the pot with water", "Boil water",
        "Get vegetables from the fridge", "Rinse the vegetables", "Chop the onion",
        "Mince the garlic", "Slice the spring onions", "Throw away the vegetable scraps",
        "Cook the noodles", "Drain the noodles", "Heat the skillet", "Stir-fry the vegetables",
        "Add soy sauce", "Turn off the stove", "Get the plates", "Serve the noodles",
        "Wipe hands with a kitchen towel", "Put away the leftovers"]),
    "omelette": ("Cooking an Omelet", [
        "Wash hands", "Get the eggs", "Get a bowl", "Crack the eggs", "Throw away the eggshells",
        "Whisk the eggs", "Get the cheese", "Chop the onion", "Melt the butter", "Heat the skillet",
        "Pour the eggs into the pan", "Flip the omelette", "Turn off the stove", "Get the plates",
        "Serve the omelette", "Rinse the pan"]),
    "scrambled": ("Cooking Scrambled Eggs", [
        "Wash hands", "Get the eggs", "Get the butter", "Get a bowl", "Crack the eggs",
        "Throw away the eggshells", "Whisk the eggs", "Get the milk", "Heat the skillet",
        "Pour the eggs into the pan", "Stir the eggs", "Get the spices", "Turn off the stove",
        "Get the plates", "Serve the scrambled eggs", "Rinse the pan"]),
    "tomato_eggs": ("Cooking Tomato & Eggs", [
        "Wash hands", "Get the eggs", "Wash the tomatoes", "Slice the tomatoes", "Crack the eggs",
        "Whisk the eggs", "Heat the skillet", "Pour the eggs into the pan", "Stir the eggs",
        "Fry the tomatoes", "Get the spices", "Turn off the stove", "Serve the scrambled eggs",
        "Throw away the eggshells", "Rinse the pan"]),
    "tomato_salad": ("Making Cucumber & Tomato Salad", [
        "Wash hands", "Get vegetables from the fridge", "Get the cucumber", "Wash the tomatoes",
        "Get a bowl", "Slice the tomatoes", "Dice the cucumber", "Throw away the vegetable scraps",
        "Get the olive oil", "Mix the dressing", "Toss the salad", "Serve the salad",
        "Wash the cutting board", "Wipe the table", "Put away the leftovers"]),
    "asian_salad": ("Making Sesame-Ginger Asian Salad", [
        "Wash hands", "Get vegetables from the fridge", "Rinse the lettuce", "Rinse the vegetables",
        "Shred the lettuce", "Peel the carrot", "Grate the ginger", "Mince the garlic",
        "Toast the sesame seeds", "Get a bowl", "Mix the dressing", "Toss the salad",
        "Serve the salad", "Wash the cutting board", "Throw away the vegetable scraps"]),
    "greek_salad": ("Making Greek Salad", [
        "Wash hands", "Get the cucumber", "Get the cheese", "Rinse the lettuce",
        "Wash the tomatoes", "Slice the tomatoes", "Dice the cucumber", "Shred the lettuce",
        "Get the olive oil", "Get a bowl", "Mix the dressing", "Toss the salad", "Serve the salad",
        "Throw away the paper towel", "Put away the leftovers"]),
    "latte": ("Making Coffee latte", [
        "Wash hands", "Fill the coffee machine with water", "Get a mug", "Grind the coffee beans",
        "Brew espresso", "Empty the coffee grounds", "Get the milk", "Warm the milk",
        "Steam the milk", "Put the milk back", "Pour the latte", "Clean the steam wand",
        "Get the sugar", "Serve the latte", "Wipe the table"]),
    "chai": ("Making Chai Tea", [
        "Wash hands", "Fill the kettle", "Get the tea leaves", "Grate the ginger",
        "Fill the pot with water", "Boil water", "Get the milk", "Simmer the chai",
        "Heat water in the microwave", "Brew hot water for tea", "Get the sugar", "Get a mug",
        "Turn off the stove", "Put the milk back", "Serve the chai"]),
    "pasta": ("Cooking Pasta", [
        "Wash hands", "Get the pasta", "Fill the pot with water", "Boil water", "Chop the onion",
        "Mince the garlic", "Defrost the vegetables", "Cook the pasta", "Drain the pasta",
        "Get the olive oil", "Get the spices", "Turn off the stove", "Warm the plate",
        "Serve the pasta", "Put away the leftovers"]),
}
# fmt: on


def _check_activities() -> None:
    for key, (_, recipe) in ACTIVITIES.items():
        for name in recipe:
            if name not in KEYSTEP_BY_NAME:
                raise AssertionError(f"activity {key!r} names unknown keystep {name!r}")
        two = [name for name in recipe if len(KEYSTEP_BY_NAME[name].stations) == 2]
        if not 1 <= len(two) <= 3:
            raise AssertionError(f"activity {key!r} has {len(two)} two-station keysteps: {two}")
    for name, (second, _) in TWO_STATIONS.items():
        keystep = KEYSTEP_BY_NAME.get(name)
        if keystep is None or second not in STATION_KINDS or second == keystep.kind:
            raise AssertionError(f"TWO_STATIONS[{name!r}]: bad keystep or station {second!r}")


_check_activities()


def rephrasings() -> dict[str, list[str]]:
    """{description: [rephrasings]} for every keystep (the ROOT/rephrasings.json content)."""
    return {k.description: list(k.rephrasings) for k in KEYSTEPS}


# ---------------------------------------------------------------------------
# Captions.
# ---------------------------------------------------------------------------

_WHERE = {
    "left": ("on the left", "to the left"),
    "centre": ("ahead", "in front"),
    "right": ("on the right", "to the right"),
}

_OPENERS = (
    "A kitchen view:",
    "In this kitchen:",
    "Looking around the kitchen:",
    "A first-person view of a kitchen:",
)


def caption(
    stations_in_view, wall_colour: str, floor_desc: str, rng: np.random.Generator | None = None
) -> str:
    """A caption for a frame.

    `stations_in_view` lists (kind, colour_name, where) by decreasing image area,
    `where` in {"left", "centre", "right"}. With `rng` None the caption is the
    canonical one (first synonym everywhere); otherwise words are drawn from
    `rng` for training-time variety.
    """

    def pick(options):
        return options[0] if rng is None else options[rng.integers(len(options))]

    parts = []
    for kind, colour, where in stations_in_view[:3]:
        parts.append(
            f"a {colour} {pick(KIND_NOUNS[kind])} {pick(KIND_USES[kind])} {pick(_WHERE[where])}"
        )
    room = f"{wall_colour} walls and a {floor_desc} floor"
    if not parts:
        return _sentence(f"{pick(_OPENERS)} {room}, no appliances in view.")
    body = "; ".join(parts)
    return _sentence(f"{pick(_OPENERS)} {body}; {room}.")
