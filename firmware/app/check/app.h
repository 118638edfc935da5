/* stand-in, see README */
#pragma once
void appMain(void);
