<?xml version="1.0" encoding="UTF-8"?>
<!-- Signal plan "long_cycle" (README, "The intersection"): static, cycle 120 s, the paper's
     phase sequence with longer splits, NB's the most (39 s instead of 25 s: 33 % of the cycle
     instead of 27 %). A what-if plan: the models were trained on the "paper" plan only.
     One state character per link index of the compiled network:
       0 WB right (WBTR)   1 WB through (WBTR)   2 WB through (WBT)   3 WB left (WBL)
       4 NB right (NBTR)   5 NB through (NBTR)   6 NB left (NBL)
       7 EB right (EBTR)   8 EB through (EBTR)   9 EB through (EBT)  10 EB left (EBL)
     G = protected green, g = permissive green (yields to the foes netconvert derived),
     y = yellow, r = red. Clearance intervals as in "paper". -->
<additional>
    <tlLogic id="C" type="static" programID="long_cycle" offset="0">
        <phase duration="14" state="rrrrrrrGGGG" name="EB leading protected left"/>
        <phase duration="3"  state="rrrrrrrGGGy" name="EBL yellow"/>
        <phase duration="52" state="GGGgrrrGGGr" name="EW through, WBL permissive"/>
        <phase duration="4"  state="yyyyrrryyyr" name="EW yellow"/>
        <phase duration="2"  state="rrrrrrrrrrr" name="all red"/>
        <phase duration="39" state="rrrrGGGrrrr" name="NB split"/>
        <phase duration="4"  state="rrrryyyrrrr" name="NB yellow"/>
        <phase duration="2"  state="rrrrrrrrrrr" name="all red"/>
    </tlLogic>
</additional>
