"""OpenStreetMap-like names for the synthetic city's landmarks (British towns: Birmingham, Cambridge)."""

from __future__ import annotations

import numpy as np

SAINTS = ("Barnabas", "Mary", "Andrew", "Luke", "Peter", "Michael", "John", "Giles", "Botolph", "Bene't",
          "Clement", "Edward", "Matthew", "Alban", "Chad", "Martin", "George", "Paul", "James", "Augustine")
SURNAMES = ("Merton", "Clare", "Darwin", "Newnham", "Selwyn", "Wolfson", "Harvey", "Fisher", "Ashby", "Kingsley",
            "Elmwood", "Hawthorn", "Lockwood", "Ridley", "Pemberton", "Bramley", "Chadwick", "Fenwick", "Marlow",
            "Thornton", "Ashcroft", "Holloway", "Granger", "Whitmore", "Linton", "Castleton", "Hadley", "Oakley",
            "Barrington", "Sedgwick", "Cavendish", "Rutherford", "Maxwell", "Babbage", "Hughes", "Beaumont")
PLACES = ("Victoria", "Alexandra", "Jubilee", "Coronation", "Queens", "Kings", "Albert", "Midsummer", "Parker's",
          "Christ's", "Jesus", "Coldham's", "Lammas", "Sheep's", "Highfield", "Moseley", "Edgbaston", "Selly",
          "Bournville", "Harborne", "Kings Heath", "Sparkhill", "Aston", "Handsworth", "Erdington", "Chesterton",
          "Romsey", "Cherry Hinton", "Trumpington", "Arbury", "Histon", "Mill Road", "Ladywood", "Digbeth")
SHOPS = ("One Stop", "Tesco Express", "Sainsbury's Local", "Co-op Food", "Aldi", "Lidl", "Spar", "Londis",
         "Iceland", "Morrisons Daily", "Premier Stores", "Costcutter", "Boots", "Halfords", "B&Q", "Screwfix",
         "Wickes", "Pets at Home", "Currys", "Argos", "Homebase", "Majestic Wine", "Farmfoods", "Home Bargains")
PUBS = ("The Red Lion", "The Eagle", "The Mitre", "The Plough", "The Royal Oak", "The White Hart", "The Crown",
        "The Fountain", "The Anchor", "The Bell", "The Swan", "The Kings Arms", "The Prince Albert", "The Volunteer",
        "The Cambridge Blue", "The Elm Tree", "The Green Dragon", "The Old Spring")
HALL_KINDS = ("Hall", "House", "Court", "Building", "Centre", "Lodge")
OFFICE_KINDS = ("House", "Court", "Point", "Tower", "Chambers", "Plaza")
CIVIC = ("Library", "Community Centre", "Medical Centre", "Leisure Centre", "Fire Station", "Police Station",
         "Health Centre", "Methodist Church", "Baptist Church", "Scout Hut", "Sports Centre", "Post Office")
PARK_KINDS = ("Park", "Gardens", "Green", "Recreation Ground", "Playing Fields", "Common")
SCHOOL_KINDS = ("Primary School", "Academy", "High School", "Junior School", "Infant School")
HOTELS = ("Premier Inn", "Travelodge", "Holiday Inn Express", "Ibis Budget", "Hilton Garden Inn")
STREETS = ("Mill Road", "Station Road", "High Street", "Church Lane", "Victoria Road", "Hills Road", "Park Street",
           "Regent Street", "Trinity Street", "Green Street", "King Street", "Newmarket Road", "Bristol Road",
           "Pershore Road", "Coventry Road", "Stratford Road", "Hagley Road", "Broad Street", "Tenby Street",
           "Chapel Street", "Princes Avenue", "Elm Grove", "Oak Avenue", "Cedar Close", "Ash Way")


class NamePool:
    """Hands out unique landmark names for one map, drawn with the map's generator."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.used: set[str] = set()

    def _pick(self, make, tries: int = 40) -> str:
        for _ in range(tries):
            name = make()
            if name not in self.used:
                self.used.add(name)
                return name
        base = make()
        k = 2
        while f"{base} {k}" in self.used:
            k += 1
        self.used.add(f"{base} {k}")
        return f"{base} {k}"

    def choice(self, seq):
        return seq[int(self.rng.integers(len(seq)))]

    def church(self) -> str:
        return self._pick(lambda: f"St {self.choice(SAINTS)}'s Church" if self.rng.random() < 0.5
                          else f"St {self.choice(SAINTS)} Church")

    def hall(self) -> str:
        return self._pick(lambda: f"{self.choice(SURNAMES)} {self.choice(HALL_KINDS)}")

    def college(self) -> str:
        return self._pick(lambda: f"{self.choice(SURNAMES)} College" if self.rng.random() < 0.5
                          else f"{self.choice(SURNAMES)} Hall")

    def office(self) -> str:
        return self._pick(lambda: f"{self.choice(SURNAMES)} {self.choice(OFFICE_KINDS)}")

    def shop(self) -> str:
        return self._pick(lambda: self.choice(SHOPS))

    def pub(self) -> str:
        return self._pick(lambda: self.choice(PUBS))

    def civic(self) -> str:
        return self._pick(lambda: f"{self.choice(PLACES)} {self.choice(CIVIC)}")

    def park(self) -> str:
        return self._pick(lambda: f"{self.choice(PLACES)} {self.choice(PARK_KINDS)}")

    def school(self) -> str:
        return self._pick(lambda: f"{self.choice(PLACES)} {self.choice(SCHOOL_KINDS)}")

    def hotel(self) -> str:
        return self._pick(lambda: self.choice(HOTELS))

    def car_park(self, owner: str | None) -> str:
        if owner:
            return self._pick(lambda: f"{owner} car park")
        return self._pick(lambda: f"{self.choice(STREETS)} car park")

    def street(self) -> str:
        return self.choice(STREETS)
