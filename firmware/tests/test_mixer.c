#include "test.h"
void suite_mixer(void) {}
