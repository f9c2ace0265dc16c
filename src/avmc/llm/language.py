"""Whether a task is written in English, the one language the offline reader reads.

The reader's encoder (all-MiniLM-L6-v2) and its training texts are English; a text in another
language comes back with confident labels, mostly wrong. :func:`foreign_language` names the
language or script a text is written in when it is not English, by two rules and no model:

* a script other than Latin (CJK, kana, Hangul, Cyrillic, Greek, Arabic, Hebrew, Devanagari,
  Thai) for at least a third of its letters;
* in Latin script, at least two distinct function words of one of German, French, Spanish,
  Italian, Portuguese or Dutch (words no English sentence uses: "und", "nicht", "avec", "pour",
  "muy", "não", "niet", ...), more of them than distinct English function words ("the", "to",
  "and", ...).

An English text that quotes a foreign word or two ("the Ming vase from the château") stays
English: the foreign words must outnumber its own function words.
"""

from __future__ import annotations

import re
import unicodedata

__all__ = ["foreign_language"]

# the script of a letter, by the first word of its Unicode name
SCRIPTS = {"CJK": "Chinese or Japanese", "HIRAGANA": "Japanese", "KATAKANA": "Japanese",
           "HANGUL": "Korean", "CYRILLIC": "a Cyrillic script", "GREEK": "Greek",
           "ARABIC": "Arabic", "HEBREW": "Hebrew", "DEVANAGARI": "Hindi or another Devanagari "
           "script", "THAI": "Thai"}
FOREIGN_SCRIPT_SHARE = 1 / 3

# function words of each language that are no English word (nor a common loan or a prefix:
# "die", "is", "no", "a", "as", "do", "van", "per", "non", "piano", "sin" are left out)
FUNCTION_WORDS = {
    "German": ("und", "der", "das", "nicht", "ist", "mit", "auf", "den", "dem", "ein", "eine",
               "einen", "nur", "zum", "zur", "sich", "wie", "kein", "keine", "soll", "sollte",
               "bitte", "sehr", "auch", "aber", "oder", "wenn", "dass", "zu", "ohne", "schnell",
               "langsam", "ziel", "darf", "nie", "ich", "wir", "sie", "es", "vom", "beim",
               "als", "gegen", "niemals", "immer", "mehr", "weniger", "nach", "über",
               "stärker", "schneller", "drücke"),
    "French": ("le", "la", "les", "et", "ne", "pas", "est", "une", "des", "du", "au", "aux",
               "avec", "sans", "pour", "très", "vite", "doucement", "il", "elle", "vous",
               "sur", "dans", "surtout", "mais", "ou", "qui", "que", "jamais", "cible", "lentement",
               "rapidement", "ce", "cette", "être", "sont", "faut"),
    "Spanish": ("el", "los", "las", "y", "es", "una", "muy", "con", "para", "por",
                "que", "del", "rápido", "despacio", "objetivo", "nunca", "pero", "sobre",
                "más", "está", "hay", "tiempo", "cuidado", "la"),
    "Italian": ("il", "gli", "e", "è", "una", "con", "senza", "molto",
                "che", "di", "del", "della", "sul", "nella", "veloce", "mai", "ma",
                "la", "più", "obiettivo", "sempre", "toccare"),
    "Portuguese": ("o", "os", "e", "não", "é", "uma", "com", "sem", "para", "muito", "que",
                   "da", "dos", "das", "na", "rápido", "devagar", "nunca", "mas", "mais",
                   "alvo", "tocar", "você"),
    "Dutch": ("het", "een", "en", "niet", "met", "voor", "naar", "zeer", "snel", "langzaam",
              "nooit", "maar", "te", "de", "doel", "alsjeblieft", "zonder", "raak", "geen",
              "moet"),
}
ENGLISH_WORDS = ("the", "a", "an", "and", "to", "of", "is", "it", "not", "be", "on", "in", "at",
                 "with", "for", "from", "as", "by", "this", "that", "do", "don't", "you", "your",
                 "its", "it's", "or", "but", "if", "please", "must", "should", "no", "never",
                 "near", "than", "more", "so", "go", "get", "keep", "what", "are", "was", "we",
                 "i")
WORD = re.compile(r"[^\W\d_]+(?:'[^\W\d_]+)?")


def _script(character: str) -> str | None:
    try:
        return unicodedata.name(character).split()[0]
    except ValueError:
        return None


def foreign_language(text: str) -> str | None:
    """The language (or script) ``text`` is written in if it is not English, else None."""
    letters = [c for c in text if c.isalpha()]
    if not letters:
        return None
    scripts = [SCRIPTS[s] for c in letters if (s := _script(c)) in SCRIPTS]
    if len(scripts) >= FOREIGN_SCRIPT_SHARE * len(letters):
        return max(set(scripts), key=scripts.count)
    words = {w.lower() for w in WORD.findall(text)}  # distinct: "schnell, schnell" is one
    english = sum(w in ENGLISH_WORDS for w in words)
    counts = {language: sum(w in vocabulary for w in words)
              for language, vocabulary in FUNCTION_WORDS.items()}
    language = max(counts, key=counts.get)
    if counts[language] >= 2 and counts[language] > english:
        return language
    return None
