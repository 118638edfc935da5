#include "test.h"
void suite_localization(void) {}
